"""One (method, task, preset) made ready to evaluate: data, planner, trained-or-reused model, eval config.

Shared by `bench.run` (one cell from the command line), `bench.sweep` (many cells) and `bench.report.film` (films),
each of which resolves its names once (`bench.evaluation.run_spec.resolve_run`) and passes the `RunSpec` here.
Training is serialised per model folder with an exclusive `flock`, so two processes that need the same model
(a resumed sweep beside a straggler, two sweeps sharing a checkpoint dir) never write one checkpoint together: the
second waits, then reuses what the first trained.
"""
from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.evaluation.run_spec import MethodUnavailable, RunSpec, resolve_run
from methods.provenance import dexbench_home

TRAINED_MARKER = "TRAINED.json"


def default_ckpt_dir(ckpt_dir=None) -> Path:
    return Path(ckpt_dir).expanduser() if ckpt_dir else dexbench_home() / "checkpoints"


@contextmanager
def model_lock(run_dir: Path):
    """Exclusive lock on one model folder (released when the holder exits or dies)."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    lock_path = run_dir.parent / f".{run_dir.name}.lock"
    with open(lock_path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _trained_step(run_dir: Path) -> int | None:
    """The step the last finished training run of `run_dir` ended at (None: never finished)."""
    marker = run_dir / TRAINED_MARKER
    try:
        return int(json.loads(marker.read_text())["step"])
    except (ValueError, OSError, KeyError, TypeError):
        return None


def is_trained(run_dir: Path, steps: int) -> bool:
    """A finished local model of at least `steps`, or a shipped model (`bench.shipped`) of exactly `steps`."""
    from bench.shipped import shipped_step

    step = _trained_step(run_dir)
    return (step is not None and step >= steps) or shipped_step(run_dir.name) == steps


def _load_kept(planner, preset, meta, run_dir: Path, device: str, t0: float) -> dict | None:
    """Load the kept checkpoint of exactly the preset's step without the training lock, or None. A kept checkpoint
    (``methods.checkpoint.keep_checkpoint``) is never rewritten or pruned, so it can be read while a trainer holds
    the lock to continue the same run (a learning curve's diagnostics beside its training)."""
    from methods.checkpoint import KEEP_FILE, CheckpointError, checkpoint_at

    finished = _trained_step(run_dir)
    if finished is None or finished < preset.train.steps:
        return None
    try:
        folder = checkpoint_at(run_dir, preset.train.steps)
    except CheckpointError:
        return None
    if not (folder / KEEP_FILE).is_file():
        return None
    planner.to(device)
    step = planner.load_trained(run_dir, meta, step=preset.train.steps)
    return {"trained": False, "loaded_step": step, "run_dir": str(run_dir), "wall_s": time.perf_counter() - t0}


def train_or_load(planner, data, preset, meta, run_dir: Path, device: str, retrain: bool = False) -> dict:
    """Reuse a finished model in `run_dir`, else train (resuming from its checkpoints); returns what happened."""
    from bench.shipped import load_into as load_shipped, shipped_model, shipped_step
    from methods.base import EpisodeBatch
    from methods.checkpoint import CheckpointError, checkpoint_at, checkpoint_step, keep_checkpoint, latest_checkpoint

    t0 = time.perf_counter()
    kept = None if retrain else _load_kept(planner, preset, meta, run_dir, device, t0)
    if kept is not None:
        return kept
    with model_lock(run_dir):
        if retrain and run_dir.exists():
            shutil.rmtree(run_dir)
        finished = _trained_step(run_dir)
        if finished is not None:  # models finished before KEEP files existed get theirs now
            try:
                keep_checkpoint(checkpoint_at(run_dir, finished))
            except CheckpointError:
                pass
        if finished is not None and finished >= preset.train.steps:
            planner.to(device)  # no fit_normalizers: the normalisers are submodules, loaded from the checkpoint
            # exactly the preset's step: a model trained further (a training-budget study) keeps this checkpoint
            # (methods.checkpoint.keep_checkpoint), and results keyed by this step count must come from it
            try:
                step = planner.load_trained(run_dir, meta, step=preset.train.steps)
            except CheckpointError as e:
                raise CheckpointError(f"model {run_dir.name} was trained past step {preset.train.steps} and the "
                                      f"checkpoint of that step is gone: {e}. Retrain it (--retrain) or use "
                                      f"another --ckpt-dir") from None
            return {"trained": False, "loaded_step": step, "run_dir": str(run_dir),
                    "wall_s": time.perf_counter() - t0}
        shipped = None if retrain else shipped_model(run_dir.name)
        if shipped is not None and shipped_step(run_dir.name) == preset.train.steps:
            planner.to(device)
            step = load_shipped(planner, shipped, meta)
            return {"trained": False, "loaded_step": step, "run_dir": str(run_dir), "shipped": str(shipped),
                    "wall_s": time.perf_counter() - t0}
        if not isinstance(data, EpisodeBatch):
            raise CheckpointError(f"model {run_dir.name} is not trained to step {preset.train.steps}, and only "
                                  f"a summary of its training data was loaded")
        latest = latest_checkpoint(run_dir)
        latest_step = checkpoint_step(latest) if latest is not None else None
        if latest_step is not None and latest_step > preset.train.steps:  # an unfinished longer run
            raise CheckpointError(f"model {run_dir.name} has a checkpoint past step {preset.train.steps} "
                                  f"({latest.name}) but no finished run of that step; train it to "
                                  f"{latest_step} or more, or use another --ckpt-dir")
        result = planner.fit(data, preset.train, run_dir, meta, device=device, resume=True,
                             speed=preset.train_speed())
        if result.checkpoint is not None:
            keep_checkpoint(result.checkpoint)
        info = {"trained": True, "step": result.step, "resumed_from": result.resumed_from, "run_dir": str(run_dir),
                "last_logs": result.last_logs, "wall_s": time.perf_counter() - t0}
        run_dir.mkdir(parents=True, exist_ok=True)
        marker = run_dir / TRAINED_MARKER
        tmp = marker.with_name(marker.name + ".tmp")
        tmp.write_text(json.dumps({"step": result.step, "meta": meta.as_dict(), "train_wall_s": info["wall_s"],
                                   "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}))
        os.replace(tmp, marker)
        return info


def eval_config_for(task, preset, planner_config, *, tries=None, seeds=None, sampler=None, steps=None,
                    plan_horizon=None, replan_every=None, max_episode_steps=None, split="test", device="cpu",
                    timing_episodes=None, progress=True):
    """The preset's protocol with explicit overrides; horizons per task, capped at the model's train horizon."""
    from bench.evaluation import EvalConfig, horizons_for

    proto = preset.protocol
    hz = horizons_for(task, train_horizon=getattr(planner_config, "horizon", None), plan_horizon=plan_horizon,
                      replan_every=replan_every)
    return EvalConfig(tries=tries or proto.tries, seeds=seeds or proto.seeds, sampler=sampler or proto.sampler,
                      steps=steps or proto.steps, plan_horizon=hz.plan_horizon, replan_every=hz.replan_every,
                      max_episode_steps=max_episode_steps or proto.max_episode_steps, split=split, device=device,
                      progress=progress,
                      timing_episodes=proto.timing_episodes if timing_episodes is None else timing_episodes)


@dataclass
class Prepared:
    """Everything between the command line and `evaluate`: the resolved run, what it builds and what identifies its
    model."""

    spec: RunSpec
    planner: Any
    data: Any
    meta: Any
    run_dir: Path
    train_info: dict = field(default_factory=dict)
    load_episodes: Any = None  # () -> EpisodeBatch, when `data` is only a DatasetSummary

    @property
    def method(self) -> str:
        return self.spec.method

    @property
    def task(self):
        return self.spec.task

    @property
    def preset(self):
        return self.spec.preset

    @property
    def problem(self):
        return self.spec.problem

    @property
    def model_key(self) -> str:
        return self.meta.key()

    def ensure_trained(self, device: str = "cpu", retrain: bool = False, log=None) -> dict:
        from methods.base import EpisodeBatch

        if self.load_episodes is not None and not isinstance(self.data, EpisodeBatch) and (
                retrain or not is_trained(self.run_dir, self.preset.train.steps)):  # the model has gone since
            self.data = self.load_episodes()
        self.train_info = train_or_load(self.planner, self.data, self.preset, self.meta, self.run_dir, device,
                                        retrain)
        if log:
            where = self.train_info.get("shipped") or self.run_dir
            log(("trained" if self.train_info["trained"] else "reused shipped" if "shipped" in self.train_info
                 else "reused") + f" model in {where} ({self.train_info['wall_s']:.1f} s)")
        return self.train_info

    def eval_config(self, **overrides):
        return eval_config_for(self.task, self.preset, self.planner.config, **overrides)


def build_planner(spec: RunSpec):
    """A fresh planner of the resolved entry, with the spec's speed layer (`methods.accel.accelerate`: applied once,
    here). The preset's planner settings apply where the config has the field, then the sampling-time overrides."""
    import torch

    from methods.accel import accelerate
    from methods.registry import planner_of

    torch.manual_seed(spec.preset.train.seed)
    try:
        planner = planner_of(spec.entry, spec.method, spec.problem, defaults=spec.preset.planner,
                             **spec.planner_overrides)
    except TypeError as e:
        raise MethodUnavailable(f"method {spec.method} does not take these settings ({e})") from None
    try:
        accelerate(planner, denoiser=spec.speed.denoiser, guide=spec.speed.guide_backend)
    except ValueError as e:
        raise MethodUnavailable(f"method {spec.method}: {e}") from None
    return planner


def prepare_run(spec: RunSpec, *, data_source: str = "auto", data_root=None, max_episodes=None, ckpt_dir=None,
                device: str = "cpu", retrain: bool = False, train: bool = True, data=None, log=None,
                lazy_data: bool = False, shipped_only: bool = False) -> Prepared:
    """Load data, build the planner of `spec` and (if `train`) train or reuse its model. Raises DataError or
    MethodUnavailable for user-facing problems. `data` may pass an already loaded `EpisodeBatch`. `lazy_data`:
    when the model is already trained (and not `retrain`), `data` is only the dataset's `DatasetSummary`
    (identity, size, ghost-L2 scale; cached on disk) instead of every episode: evaluating a trained model needs
    nothing more, since its normalisers come from the checkpoint. `shipped_only`: the model of this method,
    config and preset shipped in the repository (`bench.shipped`), whatever data this machine has (MethodUnavailable
    when there is none)."""
    from bench.data import DataError, dataset_identity, dataset_summary, training_episodes
    from methods.planner import checkpoint_meta

    method, task, preset = spec.method, spec.task, spec.preset
    planner = build_planner(spec)

    def shipped_by_identity():  # a shipped model of this method, training config, preset and env (any data)
        from bench.shipped import find_by_identity

        return find_by_identity(preset, checkpoint_meta(type(planner), planner.config, "", "", None), task.train_data)

    if shipped_only:
        from bench.shipped import load_summary

        shipped = shipped_by_identity()
        if shipped is None:
            raise MethodUnavailable(f"no shipped {method} model of preset {preset.name} for {task.train_data} tasks "
                                    f"under results/{preset.name}/models (python -m bench.shipped exports one)")
        data = load_summary(shipped)
    if data is None and lazy_data and not retrain:
        try:
            dataset_id, dataset_hash = dataset_identity(task, data_source, data_root, max_episodes)
        except DataError:  # no dataset here: a shipped model of this method and preset still evaluates
            from bench.shipped import load_summary

            shipped = shipped_by_identity() if max_episodes is None else None
            if shipped is None:
                raise
            data = load_summary(shipped)
            dataset_id, dataset_hash = data.dataset_id, data.dataset_hash
            if log:
                log(f"{task.id}: no local training data; using the shipped model {shipped.name} "
                    f"({shipped.relative_to(shipped.parents[3])}), trained on {dataset_id} (hash {dataset_hash})")
        meta = checkpoint_meta(type(planner), planner.config, dataset_id, dataset_hash, preset.key())
        if data is None and is_trained(default_ckpt_dir(ckpt_dir) / meta.key(), preset.train.steps):
            from bench.shipped import load_summary, shipped_model

            local = _trained_step(default_ckpt_dir(ckpt_dir) / meta.key())
            shipped = shipped_model(meta.key()) if local is None else None
            data = load_summary(shipped) if shipped is not None else dataset_summary(
                task, data_source, data_root, max_episodes)
            if log:
                log(f"{task.id}: model {meta.key()} is trained; its data is read as a summary ({len(data)} "
                    f"episodes of {data.dataset_id}, hash {data.dataset_hash})")
    if data is None:
        data = training_episodes(task, source=data_source, root=data_root, max_episodes=max_episodes)
        if log:
            log(f"{task.id}: {len(data)} training episodes from {data.dataset_id} (hash {data.dataset_hash})")
    meta = checkpoint_meta(type(planner), planner.config, data.dataset_id, data.dataset_hash, preset.key())
    run_dir = default_ckpt_dir(ckpt_dir) / meta.key()
    prep = Prepared(spec, planner, data, meta, run_dir,
                    load_episodes=lambda: training_episodes(task, data_source, data_root, max_episodes))
    if train:
        prep.ensure_trained(device, retrain, log)
    return prep


def prepare(method: str, task, preset, *, max_episode_steps: int | None = None,
            planner_overrides: dict | None = None, **options) -> Prepared:
    """`prepare_run` from names (a task id or `TaskSpec`, a preset name or `Preset`), for scripts and tests: the
    names are resolved here, once (`resolve_run`); `options` are `prepare_run`'s."""
    spec = resolve_run(method, task, preset, max_episode_steps=max_episode_steps, planner_overrides=planner_overrides)
    return prepare_run(spec, **options)


__all__ = ["MethodUnavailable", "Prepared", "RunSpec", "TRAINED_MARKER", "build_planner", "default_ckpt_dir",
           "dexbench_home", "eval_config_for", "is_trained", "model_lock", "prepare", "prepare_run", "resolve_run",
           "train_or_load"]
