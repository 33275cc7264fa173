"""Sweeps: expand tables into cells, train each needed model once, evaluate the cells, render the tables.

    python -m bench.sweep TABLE [TABLE ...] [--preset smoke|quick|paper] [--executor local|ray] [--workers N]
        [--threads N] [--ray-address ADDR] [--gpus-per-job G] [--store DIR] [--ckpt-dir DIR] [--data-root DIR]
        [--data-source auto|dapg|minari] [--device cpu|cuda] [--out DIR] [--dry-run] [--no-render]

A cell is one try of one method on one task (its `seeds` episodes run as one lock-step batch). Cells that share a
trained model (same method config, dataset id + hash and preset: all door goals share the open-90 model,
hammer_half shares hammer_full's) train it once: phase 1 trains every missing model (one job per model), phase 2
evaluates the cells (one job per method x task x guide, split by tries when there are fewer jobs than workers).
Finished cells are in the store (`bench.store`; default `$DEXBENCH_HOME/store`); a rerun of the same command skips
them, retrains nothing that finished and resumes interrupted training from its last checkpoint. Tables render from
the store to `--out` (default `results/<preset>/`), see `bench.report`.
"""
from __future__ import annotations

import argparse
import fcntl
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from bench.cells import (PlannedCell, SweepPlan, cell_preset_spec, denoiser_spec,  # noqa: F401 (the API)
                         model_identity, plan_sweep, restrict, sampling_settings)
from methods.provenance import dexbench_home


class SweepError(Exception):
    """A user-facing sweep problem: printed as one line."""


SPEED_FLAGS = ("denoiser", "guide_backend", "unet_layout")  # how jobs run, never what they compute (keys: bench.cells)


def make_jobs(plan: SweepPlan, store, preset, *, ckpt_dir, data_source, data_root, device, workers,
              speed=None, numerics=None) -> tuple:
    from bench.evaluation.cell import default_ckpt_dir, is_trained

    base = {"preset": preset.name, "data_source": data_source, "data_root": data_root,
            "ckpt_dir": str(default_ckpt_dir(ckpt_dir)), "device": device, "workers": workers,
            "numerics": dict(numerics or {}), **{k: v for k, v in (speed or {}).items() if v is not None}}
    todo = [c for c in plan.cells if not store.has(c.key)]
    needed = {c.model_key for c in todo}
    train = []
    for mkey in sorted(needed):
        if not is_trained(default_ckpt_dir(ckpt_dir) / mkey, preset.train.steps):
            method, task = plan.model_of[mkey]
            train.append(("train", {**base, "method": method, "task": task, "model_key": mkey}))
    # one job a cell: the driver stores a cell when its job returns, so a job killed mid-way loses only its own
    # cell; a job's set-up is cheap now that evaluation reads only the data summary (bench.data.dataset_summary).
    # With several workers, try-0 cells (which carry the timing episode) go first.
    lists = [((c.method, c.task, c.guide, c.model_key), [c]) for c in todo]
    if workers > 1:
        lists.sort(key=lambda gc: gc[1][0].try_idx)
    evals = [("eval", {**base, "method": m, "task": t, "guide": g, "model_key": mk,
                       "cells": [{"key": c.key, "try": c.try_idx, "spec": c.spec, "eval": c.eval} for c in cs]})
             for (m, t, g, mk), cs in lists]
    return train, evals


def model_status_lines(plan: SweepPlan, store, preset, ckpt_dir=None) -> list:
    """One line a model: its key, the methods whose cells it serves, its training state and its cells' progress,
    so a resumed sweep says up front what it will train and from which checkpoint."""
    from bench.evaluation.cell import default_ckpt_dir, is_trained
    from bench.shipped import REPO, shipped_model, shipped_step
    from methods.checkpoint import CheckpointError, checkpoint_at, latest_checkpoint

    methods: dict = {}
    cells: dict = {}
    for c in plan.cells:
        methods.setdefault(c.model_key, set()).add(c.method)
        cells.setdefault(c.model_key, []).append(c.key)
    lines = []
    for mkey in plan.model_of:
        run_dir = default_ckpt_dir(ckpt_dir) / mkey
        if is_trained(run_dir, preset.train.steps):
            try:
                checkpoint_at(run_dir, preset.train.steps)
                state = "trained"
            except CheckpointError:
                shipped = shipped_model(mkey) if shipped_step(mkey) == preset.train.steps else None
                state = (f"shipped in {shipped.relative_to(REPO)}" if shipped is not None else
                         f"trained past step {preset.train.steps}, whose checkpoint is gone (retrain it)")
        else:
            try:
                ck = latest_checkpoint(run_dir)
            except CheckpointError as e:
                ck, state = None, f"broken checkpoint ({e})"
            else:
                state = f"resumes from {ck.name}" if ck else "not started"
            state = f"to train to step {preset.train.steps}, {state}"
        done = sum(store.has(k) for k in cells[mkey])
        lines.append(f"  model {mkey} ({', '.join(sorted(methods[mkey]))}): {state}; "
                     f"{done}/{len(cells[mkey])} cells done")
    return lines


def order_jobs(train: list, evals: list, workers: int) -> list:
    """One job list. With one worker each model's evaluations follow its training (cells of trained models first),
    so finished cells reach the store, and the tables, while later models still train. With several workers every
    training job goes first: an evaluation started beside its model's training would only wait on its lock."""
    if workers > 1:
        return train + evals
    pending = {job["model_key"] for _, job in train}
    out = [j for j in evals if j[1]["model_key"] not in pending]
    for t in train:
        out.append(t)
        out.extend(j for j in evals if j[1]["model_key"] == t[1]["model_key"])
    return out


@contextmanager
def store_lock(store):
    store.root.mkdir(parents=True, exist_ok=True)
    fh = open(store.root / ".sweep.lock", "a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"another sweep is running on the store {store.root}; wait for it or use --store") \
                from None
        yield
    finally:
        fh.close()


def run_sweep(tables, preset, *, store, executor, ckpt_dir=None, data_source="auto", data_root=None, device="cpu",
              workers=1, progress=True, log=None, speed=None, numerics=None) -> dict:
    """Train what is missing and evaluate every cell of `tables` not in `store`. `speed`: {"denoiser",
    "guide_backend", "unet_layout"} for the jobs (None: the defaults); the denoiser is part of a cell's key where
    it changes results (`bench.cells.denoiser_spec`)."""
    from tqdm.auto import tqdm

    from bench.evaluation.cell import default_ckpt_dir
    from bench.sweep.transport import install_bundle

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    with store_lock(store):
        store.clean_temporaries()
        speed = {k: v for k, v in (speed or {}).items() if v is not None}
        unknown = sorted(set(speed) - set(SPEED_FLAGS))
        if unknown:
            raise SweepError(f"unknown speed option(s) {', '.join(unknown)}; valid: {', '.join(SPEED_FLAGS)}")
        plan = plan_sweep(tables, preset, data_source=data_source, data_root=data_root, device=device,
                          denoiser=speed.get("denoiser"), numerics=numerics)
        for (method, task, guide, _), why in plan.skipped.items():
            log(f"skip {method} on {task}{' with ' + guide if guide else ''}: {why}")
        keys = {c.key for c in plan.cells}
        bad = store.unreadable(sorted(keys))
        if bad:
            log(f"{len(bad)} stored cell file(s) do not parse and are redone: {', '.join(map(str, bad))}")
        done0 = sum(store.has(k) for k in keys)
        train, evals = make_jobs(plan, store, preset, ckpt_dir=ckpt_dir, data_source=data_source,
                                 data_root=data_root, device=device, workers=workers, speed=speed,
                                 numerics=numerics)
        log(f"{len(plan.cells)} cells ({done0} already done), {len(plan.model_of)} models "
            f"({len(train)} to train), {len(evals)} eval jobs on {executor.name} x{workers}")
        bar = tqdm(total=len(keys), initial=done0, desc="cells", unit="cell", disable=not progress, dynamic_ncols=True)
        state = {"last": 0.0}

        def poll():
            if time.perf_counter() - state["last"] >= 1.0:
                state["last"] = time.perf_counter()
                bar.refresh()

        errors = []
        try:
            jobs = order_jobs(train, evals, workers)
            for i, res, err in executor.run(jobs, poll):
                phase = jobs[i][0]
                if err:
                    errors.append(f"{phase} {err}")
                    log(f"{phase} job failed: {err}")
                elif phase == "train":
                    if res.get("bundle") is not None:  # trained where this disk is not: keep a copy here
                        install_bundle(default_ckpt_dir(ckpt_dir) / res["model_key"], res.pop("bundle"))
                    log(f"model {res['model_key']} ready ({res.get('wall_s', 0):.0f} s)")
                else:  # the driver is the store's only writer
                    for key, record in res["records"]:
                        store.put(key, record)
                        bar.update(1)
            poll()
        finally:
            bar.close()
        done = sum(store.has(k) for k in keys)
    return {"cells": len(keys), "done": done, "done_before": done0, "skipped": len(plan.skipped),
            "errors": errors, "models": len(plan.model_of), "trained": len(train), "wall_s": time.perf_counter() - t0,
            "plan": plan}


# ----- command line ---------------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SweepError(message)


def _parser():
    from bench.sweep.executors import EXECUTORS

    p = _Parser(prog="python -m bench.sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("tables", nargs="+", help="table names (bench.tables.TABLES)")
    p.add_argument("--preset", default="smoke")
    p.add_argument("--methods", default=None, help="comma-separated method ids: run only these entries")
    p.add_argument("--tasks", default=None, help="comma-separated task ids: run only these entries")
    p.add_argument("--executor", default="local", help=f"one of {', '.join(EXECUTORS)}")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel jobs (default: the CPU count; with --device cuda and the local executor, the GPU "
                        "count, one worker pinned to each GPU)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per job (default 1)")
    p.add_argument("--ray-address", default=None, help="join this Ray cluster (default: start a local one, whatever RAY_ADDRESS says)")
    p.add_argument("--gpus-per-job", type=float, default=None,
                   help="Ray: GPUs each job asks for (default 1 with --device cuda, 0 on the CPU; "
                        "bench.sweep.placement)")
    p.add_argument("--store", default=None, help="results store (default $DEXBENCH_HOME/store)")
    p.add_argument("--ckpt-dir", default=None,
                   help="model folders (default $DEXBENCH_HOME/checkpoints); with --executor ray each node uses "
                        "this path on its own disk (or a shared folder), and the driver keeps a copy of every model")
    p.add_argument("--data-root", default=None)
    p.add_argument("--data-source", default="auto")
    p.add_argument("--device", default="cpu")
    p.add_argument("--denoiser", default=None, choices=["eager", "jit", "gemm", "inductor"],
                   help="how planning runs the denoiser (default jit; gemm and inductor cells get keys of their own)")
    p.add_argument("--guide-backend", default=None, choices=["graph", "eager"],
                   help="how reward guidance is evaluated (default graph: bitwise the eager result on the CPU)")
    p.add_argument("--unet-layout", default=None, choices=["channels_first", "time_major"],
                   help="training speed option: time_major trains the same model key ~1.5x faster on a CPU "
                        "(float-rounding equal, not bit for bit)")
    p.add_argument("--tf32", action="store_true", help="CUDA: allow TF32 matrix products and convolutions "
                   "(default off: fp32, CPU-equal to tolerance; methods.numerics)")
    p.add_argument("--deterministic", action="store_true",
                   help="CUDA: deterministic algorithms only (bit-identical reruns on one device; slower)")
    p.add_argument("--out", default=None, help="where tables go (default results/<preset>/)")
    p.add_argument("--dry-run", action="store_true", help="print the plan (cells, models, skips) and stop")
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p


def stored_methods(store, table, preset_name: str) -> list[str]:
    """Registered methods the table does not list but the store has cells of, on the table's tasks and preset."""
    from methods.registry import METHODS

    listed, tasks = {e.method for e in table.entries}, {e.task for e in table.entries}
    found = set()
    for key in store.keys():
        spec = (store.get(key) or {}).get("spec") or {}
        m = spec.get("method")
        if m in METHODS and m not in listed and spec.get("task") in tasks and \
                (spec.get("preset") or {}).get("name") == preset_name:
            found.add(m)
    return sorted(found)


def _check_ids(methods, tasks) -> None:
    from bench.tasks import UnknownTaskError, get_task
    from methods import registry

    valid = [m.id for m in registry.list_methods()]
    for m in sorted(methods or ()):
        if m not in valid:
            raise SweepError(f"unknown method {m!r}; valid methods: {', '.join(valid)}")
    for t in sorted(tasks or ()):
        try:
            get_task(t)
        except UnknownTaskError as e:
            raise SweepError(str(e)) from None


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        a = _parser().parse_args(argv)
        from bench.sweep.executors import ExecutorError, make_executor
        from bench.presets import UnknownPresetError, get_preset
        from bench.store import Store
        from bench.tables import UnknownTableError, get_table, unlisted_tasks, with_methods, with_tasks

        try:
            tables = [get_table(t) for t in a.tables]
            preset = get_preset(a.preset)
        except (UnknownTableError, UnknownPresetError) as e:
            raise SweepError(str(e)) from None
        methods = list(dict.fromkeys(a.methods.split(","))) if a.methods else None
        tasks = list(dict.fromkeys(a.tasks.split(","))) if a.tasks else None
        _check_ids(methods, tasks)
        # a task none of the chosen tables lists (a task of one's own) gets a column (row) in each of them
        tables = [with_tasks(t, unlisted_tasks(tables, tasks)) for t in tables]
        store = Store(a.store or dexbench_home() / "store")
        # the tables are rendered whole (every cell the store has, the rest marked not run): running a few
        # methods must not overwrite a table with fewer rows than the store holds, and a method the table does not
        # list (bc, a planner of one's own) keeps its row, whether asked for now or stored by an earlier sweep
        render = [restrict(with_methods(t, [*(methods or ()), *stored_methods(store, t, preset.name)]), None, tasks)
                  for t in tables]
        tables = [restrict(t, methods, tasks) for t in tables]
        if not any(t.entries for t in tables):
            raise SweepError("--methods / --tasks leave no entries in the chosen tables")
        from bench.data import DATA_SOURCES, is_data_source

        if not is_data_source(a.data_source):
            raise SweepError(f"unknown data source {a.data_source!r}; valid: {', '.join(DATA_SOURCES)}, "
                             "local:DATASET_ID")
        if a.threads <= 0:
            raise SweepError("--threads must be positive")
        if a.device not in ("cpu", "cuda"):
            raise SweepError(f"unknown device {a.device!r}; valid: cpu, cuda")
        if a.device == "cuda" and (a.denoiser == "gemm" or a.unet_layout == "time_major"):
            raise SweepError("--denoiser gemm and --unet-layout time_major are CPU speed paths; on CUDA leave them "
                             "out")
        out = Path(a.out) if a.out else Path(__file__).resolve().parents[2] / "results" / preset.name
        if a.dry_run:
            plan = plan_sweep(tables, preset, data_source=a.data_source, data_root=a.data_root, device=a.device,
                              denoiser=a.denoiser)
            done = sum(store.has(c.key) for c in plan.cells)
            print(f"{len(plan.cells)} cells ({done} done), {len(plan.model_of)} models, {len(plan.skipped)} skipped")
            for line in model_status_lines(plan, store, preset, a.ckpt_dir):
                print(line)
            for (m, t, g, _), why in plan.skipped.items():
                print(f"  skip {m} on {t}: {why}")
            return 0
        from bench.sweep.placement import PlacementError, resolve

        numerics = {"tf32": a.tf32, "deterministic": a.deterministic}
        if a.deterministic:  # cuBLAS reads it when it first starts in a process: before any job runs
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        try:  # before anything is scheduled: no CUDA, or GPUs asked for that the jobs cannot get, end here
            place = resolve(a.device, a.executor, workers=a.workers, gpus_per_job=a.gpus_per_job)
        except PlacementError as e:
            raise SweepError(str(e)) from None
        workers = place.workers
        try:
            ex = make_executor(a.executor, workers=workers, threads=a.threads, address=a.ray_address,
                               gpus_per_job=place.gpus_per_job, shared_ckpt_dir=a.ckpt_dir, gpu_ids=place.gpu_ids)
        except ExecutorError as e:
            raise SweepError(str(e)) from None
        try:
            res = run_sweep(tables, preset, store=store, executor=ex, ckpt_dir=a.ckpt_dir,
                            data_source=a.data_source, data_root=a.data_root, device=a.device, workers=workers,
                            progress=not a.quiet,
                            numerics=numerics,
                            speed={"denoiser": a.denoiser, "guide_backend": a.guide_backend,
                                   "unet_layout": a.unet_layout})
        finally:
            ex.close()
        print(f"{res['done']}/{res['cells']} cells done ({res['done'] - res['done_before']} this run, "
              f"{res['trained']} models trained) in {res['wall_s']:.0f} s; {res['skipped']} skipped, "
              f"{len(res['errors'])} failed jobs")
        if not a.no_render:
            from bench.report import render_tables

            plan = res["plan"] if not methods else plan_sweep(render, preset, data_source=a.data_source,
                                                              data_root=a.data_root, device=a.device,
                                                              denoiser=a.denoiser, numerics=numerics)
            for path in render_tables(render, preset, store, out, data_source=a.data_source, data_root=a.data_root,
                                      device=a.device, plan=plan):
                print(f"wrote {path}")
        return 1 if res["errors"] else 0
    except SweepError as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished cells are in the store, rerun the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
