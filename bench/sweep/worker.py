"""What a sweep worker runs: train one model, or evaluate cells of one (method, task, guide).

Jobs are plain dicts (picklable for process pools and Ray) and results are returned, never written here: the sweep
driver is the only writer of the store, so a worker on a machine without the store's disk works the same, and a
killed worker loses only the jobs it had in flight. A training job may return its finished model as a bundle
(``return_model``; ``bench.sweep.transport``) and an evaluation job may bring one (``bundle``), for machines that
share no checkpoint folder. A cell runs exactly what `bench.evaluation.evaluate` runs for that try (same seeds,
same generator seed), so a sweep's numbers equal `bench.run`'s for the same method, task and preset.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import os
import time
from pathlib import Path


def init_worker(threads: int = 1) -> None:
    """Per-process setup: torch threads, and die with the parent (Linux) so a killed sweep leaves no stragglers."""
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    import torch

    torch.set_num_threads(threads)


def job_spec(job: dict):
    """The job's names (plain strings, so jobs pickle) resolved once into its run, with the sweep's speed options:
    the U-Net layout it trains with, the denoiser and guide backends it plans with (none changes the model key)."""
    from bench.evaluation.run_spec import SpeedOptions, resolve_run

    speed = SpeedOptions(denoiser=job.get("denoiser"), guide_backend=job.get("guide_backend"),
                         unet_layout=job.get("unet_layout") or None)
    return resolve_run(job["method"], job["task"], job["preset"], speed=speed)


def _prepare(job: dict, train: bool = True, lazy_data: bool = False):
    from bench.evaluation.cell import prepare_run

    return prepare_run(job_spec(job), data_source=job.get("data_source", "auto"), data_root=job.get("data_root"),
                       ckpt_dir=job.get("ckpt_dir"), device=job.get("device", "cpu"), train=train,
                       lazy_data=lazy_data)


def train_job(job: dict) -> dict:
    prep = _prepare(job, train=False)
    if prep.model_key != job["model_key"]:
        raise RuntimeError(f"model key mismatch for {job['method']} on {job['task']}: planned {job['model_key']}, "
                           f"built {prep.model_key}")
    info = prep.ensure_trained(job.get("device", "cpu"))
    out = {"model_key": prep.model_key, **{k: v for k, v in info.items() if k != "last_logs"}}
    if job.get("return_model") and "shipped" not in info:  # a shipped model is in every checkout already
        from bench.sweep.transport import model_bundle

        out["bundle"] = model_bundle(prep.run_dir, prep.preset.train.steps)
    return out


def run_try(planner, task, cfg, try_idx: int, *, scale=None, method_id: str = "") -> dict:
    """One try of the protocol: `cfg.seeds` lock-step episodes seeded as `evaluate` seeds try `try_idx`."""
    import numpy as np

    from bench.evaluation import episode_seed, generator_seed, noise_generator, run_batch

    seeds = [episode_seed(try_idx, i, cfg.split) for i in range(cfg.seeds)]
    gseed = generator_seed(try_idx, cfg.seeds, cfg.split)
    gen = noise_generator(gseed)
    res = run_batch(planner, task, seeds, cfg, scale=scale, generator=gen,
                    meta={"task": task.id, "method": method_id, "try": try_idx})
    for i, r in enumerate(res.records):
        r["seed_index"] = i
        r["generator_seed"] = gseed
    ghosts = [r["ghost_l2"] for r in res.records if r["ghost_l2"] is not None]
    return {"episodes": res.records,
            "summary": {"try": try_idx, "success_rate": float(np.mean([r["success"] for r in res.records])),
                        "ghost_l2": float(np.mean(ghosts)) if ghosts else None, "plan_calls": res.plan_calls,
                        "plan_ms_mean": float(np.mean(res.plan_ms)), "wall_s": res.wall_s,
                        "env_steps_per_s": res.env_steps / res.wall_s if res.wall_s > 0 else None,
                        "generator_seed": gseed}}


def cell_eval_config(prep, cell: dict, device: str):
    """A cell's protocol settings: the preset's, the table's overrides (``cell["eval"]``) and the job's device (the
    model is there, and the record must say so)."""
    from bench.evaluation.cell import eval_config_for

    return eval_config_for(prep.task, prep.preset, prep.planner.config, progress=False,
                           **{"device": device, **cell["eval"]})


def eval_job(job: dict) -> dict:
    """Evaluate `job["cells"]` (dicts with key, try, spec); returns ``{"records": [[key, record], ...]}``."""
    from bench.data import state_scale
    from bench.evaluation import measure_control_frequency
    from bench.diagnostics.gate_records import stored_verdict
    from methods.numerics import current as numerics_now
    from methods.provenance import git_commit, machine, versions
    from bench.cells import denoiser_spec, sampling_settings
    from bench.store import FORMAT_VERSION
    from methods.accel import backends, effective_backends
    from methods.checkpoint import to_jsonable

    todo = job["cells"]
    t0 = time.perf_counter()
    if job.get("bundle"):  # the model, from a machine whose checkpoint folder this one does not share
        from bench.evaluation.cell import default_ckpt_dir
        from bench.sweep.transport import install_bundle

        install_bundle(default_ckpt_dir(job.get("ckpt_dir")) / job["model_key"], job["bundle"])
    prep = _prepare(job, train=False, lazy_data=True)  # a trained model's cells need only the data's summary
    if prep.model_key != job["model_key"]:
        raise RuntimeError(f"model key mismatch for {job['method']} on {job['task']}: planned {job['model_key']}, "
                           f"built {prep.model_key}")
    built = sampling_settings(prep.planner.config)
    for cell in todo:  # the key promised these sampling settings: evaluate nothing under others
        if cell["spec"].get("sampling") != built:
            raise RuntimeError(f"sampling settings mismatch for {job['method']} on {job['task']}: planned "
                               f"{cell['spec'].get('sampling')}, built {built}")
    denoiser = denoiser_spec(backends(prep.planner)["denoiser"])
    for cell in todo:  # likewise the denoiser backend, where it changes results (the sweep's --denoiser)
        if cell["spec"].get("denoiser") != denoiser.get("denoiser"):
            raise RuntimeError(f"denoiser backend mismatch for {job['method']} on {job['task']}: planned "
                               f"{cell['spec'].get('denoiser', 'jit')}, built "
                               f"{backends(prep.planner)['denoiser']}")
    train_info = prep.ensure_trained(job.get("device", "cpu"))
    guide = None
    if job.get("guide"):
        path = Path(job["guide"])
        prep.planner.set_guide(path)
        guide = {"file": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    scale = state_scale(prep.data)
    setup_s = time.perf_counter() - t0
    records = []
    for cell in todo:
        cfg = cell_eval_config(prep, cell, job.get("device", "cpu"))
        prep.planner.eval()
        t1 = time.perf_counter()
        out = run_try(prep.planner, prep.task, cfg, cell["try"], scale=scale, method_id=job["method"])
        timing = measure_control_frequency(prep.planner, prep.task, cfg, try_idx=cell["try"]) \
            if cell["try"] == 0 and cfg.timing_episodes > 0 else {}
        record = {
            "kind": "dexbench.cell", "format_version": FORMAT_VERSION,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "spec": cell["spec"], "method": job["method"], "task": prep.task.id, "try": cell["try"],
            "model_key": prep.model_key, "eval_config": to_jsonable(cfg), "guide_file": guide,
            "dataset": {"id": prep.data.dataset_id, "hash": prep.data.dataset_hash, "episodes": len(prep.data)},
            "train": {k: v for k, v in train_info.items() if k != "last_logs"},
            "gates": stored_verdict(prep.run_dir, train_info.get("loaded_step", train_info.get("step", 0)),
                                    train_info.get("shipped")),
            "summary": out["summary"], "episodes": out["episodes"], "timing": to_jsonable(timing),
            "wall_s": {"setup": setup_s, "cell": time.perf_counter() - t1},
            "concurrent_workers": job.get("workers", 1),
            **{f"{k}_backend": v for k, v in effective_backends(prep.planner, job.get("device", "cpu")).items()},
            "git": git_commit(), "machine": machine(job.get("device", "cpu")), "versions": versions(),
            "numerics": numerics_now(),
        }
        records.append([cell["key"], to_jsonable(record)])
    return {"records": records}


JOBS = {"train": train_job, "eval": eval_job}


def run_job(kind: str, job: dict):
    from methods.numerics import Numerics

    Numerics(**job.get("numerics", {})).apply()
    return JOBS[kind](job)


__all__ = ["JOBS", "eval_job", "init_worker", "run_job", "run_try", "train_job"]
