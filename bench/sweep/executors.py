"""Where sweep jobs run: this process, local worker processes, or a Ray cluster.

Every executor takes a list of (kind, job) pairs and yields `(index, result, error)` as jobs finish, calling
`poll()` about once a second while it waits (the sweep refreshes its progress bar there). A failing job does not
stop the others; its error comes back as a string with the job's description.

* `local` with 1 worker: jobs run one after the other in this process.
* `local` with N > 1 workers: a spawn-context process pool; each worker uses `threads` torch threads (default 1:
  on a CPU two busy processes with two threads each thrash) and is killed by the kernel if the sweep dies. On
  CUDA each worker is pinned to one GPU of `gpu_ids` (`CUDA_VISIBLE_DEVICES`).
* `ray`: `ray.init(address=...)` joins an existing cluster (`auto`, `ray://host:10001` or `host:6379`), or starts a
  local one with `workers` CPUs when no address is given; each job asks for `num_cpus=threads` and
  `num_gpus=gpus_per_job` (`bench.sweep.placement`: 1 by default with `--device cuda`, refused when no node has
  that many GPUs).
  Its nodes need share no disk: jobs write models into their own node's `$DEXBENCH_HOME/checkpoints` (or the
  `shared_ckpt_dir` every node sees), a training job returns its model as a bundle (`bench.sweep.transport`),
  the driver keeps a copy and puts it into Ray's object store, and the model's evaluation jobs start once it is
  there and install it on whichever node runs them. The object lives on the driver's node, so a worker node that
  dies takes only its jobs in flight with it.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import traceback
from pathlib import Path
from typing import Callable, Iterator

EXECUTORS = ("local", "ray")


class ExecutorError(RuntimeError):
    """A user-facing executor problem (Ray missing, cluster unreachable)."""


def _describe(job: dict) -> str:
    return f"{job.get('method')} on {job.get('task')}"


def _call(kind: str, job: dict, threads: int, bundle: dict | None = None):
    from bench.sweep.worker import init_worker, run_job

    init_worker(threads)
    return run_job(kind, {**job, "bundle": bundle} if bundle is not None else job)


def _pin_gpu(pins) -> None:
    """Process-pool initializer: take one GPU id (None: leave the environment alone) before torch is imported."""
    import os

    gpu = pins.get()
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = str(gpu)  # a physical id (the driver's visible list), before torch


def _format_error(e: BaseException) -> str:
    last = traceback.format_exception_only(type(e), e)[-1].strip()
    return last


class LocalExecutor:
    name = "local"

    def __init__(self, workers: int = 1, threads: int = 1, gpu_ids: tuple[str, ...] = ()):
        if workers <= 0 or threads <= 0:
            raise ExecutorError("workers and threads must be positive")
        self.workers, self.threads, self.gpu_ids = workers, threads, tuple(gpu_ids)

    def run(self, jobs: list[tuple[str, dict]], poll: Callable[[], None] = lambda: None) -> Iterator:
        if self.workers == 1:
            import torch

            from bench.sweep.worker import run_job

            before = torch.get_num_threads()
            torch.set_num_threads(self.threads)
            try:
                for i, (kind, job) in enumerate(jobs):
                    try:
                        res = run_job(kind, job)
                    except Exception as e:  # noqa: BLE001  (reported per job; the sweep goes on)
                        yield i, None, f"{_describe(job)}: {_format_error(e)}"
                    else:
                        yield i, res, None
                    poll()
            finally:
                torch.set_num_threads(before)
            return
        ctx = mp.get_context("spawn")
        n = min(self.workers, max(len(jobs), 1))
        pins = ctx.Queue()
        for i in range(n):  # worker i is pinned to GPU gpu_ids[i % len]: one CUDA context per device
            pins.put(self.gpu_ids[i % len(self.gpu_ids)] if self.gpu_ids else None)
        with cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_pin_gpu,
                                    initargs=(pins,)) as pool:
            futs = {pool.submit(_call, kind, job, self.threads): i for i, (kind, job) in enumerate(jobs)}
            pending = set(futs)
            while pending:
                done, pending = cf.wait(pending, timeout=1.0, return_when=cf.FIRST_COMPLETED)
                poll()
                for f in done:
                    i = futs[f]
                    try:
                        yield i, f.result(), None
                    except Exception as e:  # noqa: BLE001
                        yield i, None, f"{_describe(jobs[i][1])}: {_format_error(e)}"

    def close(self) -> None:
        pass


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast on a host:port nobody listens on (ray.init would retry for minutes)."""
    import socket

    hostport = address.split("://", 1)[-1]
    if address == "auto" or ":" not in hostport:
        return
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except (OSError, ValueError) as e:
        raise ExecutorError(f"cannot start or reach a Ray cluster at {address}: {e}") from None


class RayExecutor:
    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 1, threads: int = 1, gpus_per_job: float = 0.0,
                 shared_ckpt_dir: str | None = None):
        try:
            import ray
        except ImportError:
            raise ExecutorError("the Ray executor needs Ray: pip install -e '.[ray]'") from None
        self.ray, self.threads, self.gpus = ray, threads, gpus_per_job
        self.shared_ckpt_dir = shared_ckpt_dir  # a checkpoint folder every node sees (None: each node its own)
        self.started = False
        try:
            if not ray.is_initialized():
                if address:
                    _check_reachable(address)
                    ray.init(address=address, log_to_driver=False, logging_level="ERROR")
                else:
                    # "local", not None: None would join whatever cluster RAY_ADDRESS or a stale
                    # /tmp/ray/ray_current_cluster (left by any `ray start` on this machine) names.
                    ray.init(address="local", num_cpus=max(workers * threads, 1), include_dashboard=False,
                             log_to_driver=False, logging_level="ERROR")
                self.started = True
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"at {address}" if address else "locally"
            raise ExecutorError(f"cannot start or reach a Ray cluster {where}: {str(e).splitlines()[0]}") from None
        from bench.sweep.placement import PlacementError, check_ray_gpus

        try:  # a request no node can meet would leave every task pending, and ray.wait waiting, forever
            check_ray_gpus(ray.nodes(), gpus_per_job)
        except PlacementError as e:
            self.close()
            raise ExecutorError(str(e)) from None

    def run(self, jobs: list[tuple[str, dict]], poll: Callable[[], None] = lambda: None) -> Iterator:
        """Training jobs and the evaluations of models that need none start at once; a model's evaluations start
        when its training job has returned the model (or fail with it)."""
        ray = self.ray
        remote = ray.remote(num_cpus=self.threads, num_gpus=self.gpus, max_retries=0)(_call)
        training = {job["model_key"] for kind, job in jobs if kind == "train"}
        waiting: dict[str, list[int]] = {}
        models: dict[str, object] = {}  # model key -> ObjectRef of its bundle (None: a shipped model)
        refs: dict = {}

        def submit(i: int, bundle=None) -> None:
            kind, job = jobs[i]
            job = {**job, "ckpt_dir": self.shared_ckpt_dir}
            if kind == "train":
                job["return_model"] = True
            refs[remote.remote(kind, job, self.threads, bundle)] = i

        for i, (kind, job) in enumerate(jobs):
            if kind == "eval" and job["model_key"] in training:
                waiting.setdefault(job["model_key"], []).append(i)
            elif kind == "eval":
                submit(i, self._driver_model(job, models))
            else:
                submit(i)
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            poll()
            for ref in done:
                i = refs.pop(ref)
                kind, job = jobs[i]
                try:
                    res = ray.get(ref)
                except Exception as e:  # noqa: BLE001  (RayTaskError wraps the worker's exception)
                    cause = getattr(e, "cause", None) or e
                    yield i, None, f"{_describe(job)}: {_format_error(cause)}"
                    if kind == "train":
                        for j in waiting.pop(job["model_key"], []):
                            yield j, None, f"{_describe(jobs[j][1])}: its model's training failed"
                    continue
                if kind == "train":
                    bundle = res.get("bundle")
                    models[job["model_key"]] = ray.put(bundle) if bundle is not None else None
                    for j in waiting.pop(job["model_key"], []):
                        submit(j, models[job["model_key"]])
                yield i, res, None

    def _driver_model(self, job: dict, models: dict):
        """The bundle of a model the driver's own checkpoint folder holds finished (None where it holds none: a
        shipped model, in every checkout), put into the object store once."""
        mkey = job["model_key"]
        if mkey not in models:
            from bench.evaluation.cell import _trained_step
            from bench.presets import get_preset
            from bench.sweep.transport import model_bundle

            run_dir, steps = Path(job["ckpt_dir"]) / mkey, get_preset(job["preset"]).train.steps
            step = _trained_step(run_dir)
            models[mkey] = self.ray.put(model_bundle(run_dir, steps)) if step is not None and step >= steps \
                else None
        return models[mkey]

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


def make_executor(name: str, *, workers: int = 1, threads: int = 1, address: str | None = None,
                  gpus_per_job: float = 0.0, shared_ckpt_dir: str | None = None, gpu_ids: tuple[str, ...] = ()):
    if name == "local":
        return LocalExecutor(workers, threads, gpu_ids)
    if name == "ray":
        return RayExecutor(address, workers, threads, gpus_per_job, shared_ckpt_dir)
    raise ExecutorError(f"unknown executor {name!r}; valid executors: {', '.join(EXECUTORS)}")


__all__ = ["EXECUTORS", "ExecutorError", "LocalExecutor", "RayExecutor", "make_executor"]
