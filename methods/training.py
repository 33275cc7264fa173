"""One training loop for every method, and the dataset of trajectory windows.

``train(module, data, config, run_dir, meta)`` trains any ``nn.Module`` with ``loss(batch) -> (loss, logs)``:

* batches: ``BatchSampler`` draws ``batch_size`` indices uniformly *with replacement* from a seeded CPU
  ``torch.Generator`` (so the index stream is the same on CPU and CUDA) and indexes ``data`` on its device: a tensor
  ``(N, ...)``, a dict of tensors sharing ``N``, or any object with ``__len__`` and ``__getitem__(LongTensor)``
  (e.g. ``WindowDataset``). Keep the data on the training device: a batch is one gather, no DataLoader.
* Adam (lr 2e-4, batch 256 as the paper), optional gradient-norm clipping, ``EMA`` (0.995, every 10 steps, reset
  until step 2000 as Diffuser), a tqdm bar, ``metrics.jsonl`` in ``run_dir`` (interval means of every logged value,
  one JSON object per ``log_every`` steps) and TensorBoard scalars when the ``tensorboard`` package is importable.
* checkpoints every ``checkpoint_every`` steps and at the end, via ``methods.checkpoint.save_run_checkpoint``:
  groups ``model`` (the module's state_dict), ``ema`` and whatever ``extra_groups`` adds (e.g. ``normalizer``);
  ``optimizer.pt``; ``training_state.pt`` (step, CPU/CUDA global RNG states, the batch generator state).
* resume (default): if ``run_dir`` has a checkpoint, it is validated against ``meta`` and the training config
  (every field but ``steps``, ``log_every``, ``checkpoint_every``, ``keep_checkpoints``, ``keep_steps``,
  ``progress`` -- so a run can be extended), everything above is restored and training continues: N steps + resume to 2N gives bit-identical weights
  to an uninterrupted 2N-step run (same device and kernels). ``metrics.jsonl`` rows after the resumed step are
  dropped so the log has no duplicates.
* a NaN/inf loss raises ``NonFiniteLossError`` naming the step, *before* the optimiser step; nothing is saved after
  it, so the last checkpoint on disk is the last good one (named in the error). (With ``sync_every > 1`` the check
  is read every N steps instead: the error still names the first bad step and nothing is saved after it.)
* how a step runs comes from outside: ``speed`` (default ``PLAIN_STEP``: ``torch.optim.Adam(params, lr)``, the
  module's eager ``loss``, the NaN check every step) is any object with the members of ``PlainStep``. The speed
  layer's ``methods.accel.train.SpeedOptions`` is one (Adam kernels, ``torch.compile``, the time-major U-Net); the
  harness passes it, this loop never imports it. They change speed, not the result (beyond float round-off), so
  they are no ``TrainConfig`` field: out of the resume check and the checkpoint key; ``speed.record()`` is written
  beside the training config in each checkpoint.

A fresh run seeds the global RNG (``torch.manual_seed(config.seed)``) before the first step; the module's own
initialisation is the caller's business (seed before building it).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from methods.backbone.ema import EMA
from methods.rng import cuda_rng_states, restore_cuda_rng_states
from methods.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    keep_checkpoint,
    latest_checkpoint,
    load_checkpoint,
    save_run_checkpoint,
    to_jsonable,
)

__all__ = [
    "TrainConfig",
    "TrainResult",
    "NonFiniteLossError",
    "PLAIN_STEP",
    "PlainStep",
    "BatchSampler",
    "FiniteGuard",
    "LogAccumulator",
    "TrainStep",
    "WindowDataset",
    "make_windows",
    "train",
]

METRICS_FILE = "metrics.jsonl"
# training-config fields that may differ between a run and its resumption (also left out of a preset's checkpoint
# key): the run's length and bookkeeping
RESUMABLE_CHANGES = ("steps", "log_every", "checkpoint_every", "keep_checkpoints", "keep_steps", "progress")


@dataclass
class TrainConfig:
    steps: int = 500_000
    batch_size: int = 256
    lr: float = 2e-4
    grad_clip_norm: float | None = None
    ema_decay: float = 0.995
    ema_update_every: int = 10
    ema_start_step: int = 2000
    log_every: int = 100
    checkpoint_every: int = 10_000
    keep_checkpoints: int = 2
    # checkpoints of these steps are never pruned (a learning curve's points: e.g. 1k, 3k, 10k, 30k); they must be
    # multiples of checkpoint_every to be saved at all
    keep_steps: tuple[int, ...] = ()
    seed: int = 0
    progress: bool = True

    def __post_init__(self):
        off = [s for s in self.keep_steps if s % self.checkpoint_every]
        if off:
            raise ValueError(f"keep_steps {off} are not multiples of checkpoint_every ({self.checkpoint_every}), "
                             "so no checkpoint would be saved there")


class NonFiniteLossError(RuntimeError):
    def __init__(self, step: int, value: float, last_checkpoint: Path | None):
        self.step, self.value, self.last_checkpoint = step, value, last_checkpoint
        where = f"last good checkpoint: {last_checkpoint}" if last_checkpoint else "no checkpoint was saved yet"
        super().__init__(f"non-finite loss ({value}) at step {step}; training stopped before the update; {where}")


@dataclass
class TrainResult:
    step: int
    checkpoint: Path | None
    metrics_path: Path
    last_logs: dict[str, float] = field(default_factory=dict)
    ema: EMA | None = None
    resumed_from: int | None = None


class PlainStep:
    """How ``train`` runs a step unless told otherwise: Adam at ``lr``, the module's own ``loss``, the NaN check read
    back before every update. A speed layer passes another object with these five members."""

    sync_every = 1  # read the NaN check back every N steps (``FiniteGuard``)

    def optimizer(self, params, lr: float) -> torch.optim.Optimizer:
        return torch.optim.Adam(params, lr=lr)

    def after_optimizer_load(self, optimizer: torch.optim.Optimizer) -> None:
        """Called after a resumed run's optimiser state is loaded."""

    def loss_function(self, module: nn.Module) -> Callable:
        return module.loss

    def record(self) -> dict[str, Any]:
        """What a checkpoint records of how the steps ran, beside the training config."""
        return {}


PLAIN_STEP = PlainStep()


# ---------------------------------------------------------------------------------------------------------------
class BatchSampler:
    """Uniform random batches (with replacement) from ``data`` using a seeded CPU generator."""

    def __init__(self, data: Any, batch_size: int, seed: int = 0, *, non_blocking: bool = False):
        self.data = data
        self.n = len(next(iter(data.values()))) if isinstance(data, Mapping) else len(data)
        if isinstance(data, Mapping):
            for k, v in data.items():
                if len(v) != self.n:
                    raise ValueError(f"dataset field {k!r} has {len(v)} rows, expected {self.n}")
        if self.n == 0:
            raise ValueError("cannot sample batches from an empty dataset")
        self.batch_size = int(batch_size)
        self.generator = torch.Generator(device="cpu").manual_seed(int(seed))
        self.device = _data_device(data)
        # pinned + non-blocking copy of the indices to a CUDA device (same values; the host does not wait)
        self.non_blocking = bool(non_blocking) and self.device.type == "cuda"

    def sample(self):
        idx = torch.randint(0, self.n, (self.batch_size,), generator=self.generator)
        if self.non_blocking:
            idx = idx.pin_memory().to(self.device, non_blocking=True)
        else:
            idx = idx.to(self.device)
        if isinstance(self.data, Mapping):
            return {k: v[idx] for k, v in self.data.items()}
        return self.data[idx]

    def state(self) -> torch.Tensor:
        return self.generator.get_state()

    def set_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state.cpu())


def _data_device(data: Any) -> torch.device:
    if isinstance(data, torch.Tensor):
        return data.device
    if isinstance(data, Mapping):
        return next(iter(data.values())).device
    return torch.device(getattr(data, "device", "cpu"))


# ---------------------------------------------------------------------------------------------------------------
class WindowDataset:
    """All length-``horizon`` windows of a list of episodes, gathered on the fly from one padded tensor.

    Each episode ``(T, D)`` is stored once, padded at its end by repeating its last row ``horizon - 1`` times (as
    Diffuser: a window running past the end sees the final state held, e.g. the goal reached and kept).
    Windows start at every ``t`` in ``0 .. max(T - 2, 0)`` with ``pad=True`` (so every window holds at least one
    real transition; a window starting at the last row would be pure padding), or ``0 .. T - horizon`` with
    ``pad=False`` (only fully real windows; shorter episodes give none).

    ``ds[idx]`` for a LongTensor ``idx`` gives ``(B, horizon, D)`` -- or, when ``episode_fields`` (per-episode
    tensors ``(E, ...)``, e.g. each episode's goal) are given, a dict ``{"x": windows, name: field[episode]...}``.
    ``episode[i]`` and ``start[i]`` say where window ``i`` comes from; ``materialize()`` builds the full
    ``(N, horizon, D)`` tensor (memory ``N * horizon`` rows: fine for small sets, avoid for 10^6 windows).
    """

    def __init__(
        self, episodes: Sequence[Any], horizon: int, *, pad: bool = True, device=None, dtype=torch.float32,
        episode_fields: Mapping[str, Any] | None = None,
    ):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        eps = [torch.as_tensor(np.asarray(e) if not isinstance(e, torch.Tensor) else e, dtype=dtype)
               for e in episodes]
        if not eps:
            raise ValueError("no episodes")
        dims = {e.shape[-1] for e in eps}
        if any(e.ndim != 2 or len(e) == 0 for e in eps) or len(dims) != 1:
            raise ValueError("episodes must be non-empty 2-D arrays (T, D) with one common D")
        self.horizon = int(horizon)
        self.dim = dims.pop()
        lengths = [len(e) for e in eps]
        width = max(lengths) + self.horizon - 1
        buf = torch.empty(len(eps), width, self.dim, dtype=dtype)
        ep_idx, starts = [], []
        for i, e in enumerate(eps):
            buf[i, : len(e)] = e
            buf[i, len(e):] = e[-1]
            t = len(e)
            n_starts = max(t - 1, 1) if pad else max(t - self.horizon + 1, 0)
            ep_idx.append(torch.full((n_starts,), i, dtype=torch.long))
            starts.append(torch.arange(n_starts, dtype=torch.long))
        self.buffer = buf.to(device) if device is not None else buf
        dev = self.buffer.device
        self.episode = torch.cat(ep_idx).to(dev)
        self.start = torch.cat(starts).to(dev)
        if len(self.episode) == 0:
            raise ValueError(f"no windows of horizon {horizon} (pad=False and every episode is shorter)")
        self.lengths = torch.tensor(lengths, dtype=torch.long, device=dev)
        self.episode_fields = {
            k: torch.as_tensor(v).to(dev) for k, v in (episode_fields or {}).items()
        }
        for k, v in self.episode_fields.items():
            if len(v) != len(eps):
                raise ValueError(f"episode field {k!r} has {len(v)} rows for {len(eps)} episodes")
        self._offsets = torch.arange(self.horizon, device=dev)

    @property
    def device(self) -> torch.device:
        return self.buffer.device

    def __len__(self) -> int:
        return len(self.episode)

    def windows(self, idx: torch.Tensor) -> torch.Tensor:
        idx = torch.as_tensor(idx, device=self.device)
        ep = self.episode[idx]
        t = self.start[idx][:, None] + self._offsets[None, :]
        return self.buffer[ep[:, None], t]

    def __getitem__(self, idx):
        x = self.windows(idx)
        if not self.episode_fields:
            return x
        ep = self.episode[torch.as_tensor(idx, device=self.device)]
        return {"x": x, **{k: v[ep] for k, v in self.episode_fields.items()}}

    def materialize(self) -> torch.Tensor:
        return self.windows(torch.arange(len(self), device=self.device))

    def rows(self) -> torch.Tensor:
        """Every real (unpadded) row of every episode, ``(sum T, D)`` -- what a normaliser is fitted on."""
        return torch.cat([self.buffer[i, : int(n)] for i, n in enumerate(self.lengths)])


def make_windows(episodes: Sequence[Any], horizon: int, *, pad: bool = True, device=None) -> torch.Tensor:
    """All length-``horizon`` windows as one ``(N, horizon, D)`` tensor (see ``WindowDataset``)."""
    return WindowDataset(episodes, horizon, pad=pad, device=device).materialize()


# ---------------------------------------------------------------------------------------------------------------
def _rng_state(sampler: BatchSampler) -> dict:
    state = {"torch_cpu": torch.get_rng_state(), "sampler": sampler.state()}
    cuda = cuda_rng_states()
    if cuda is not None:
        state["torch_cuda"] = cuda
    return state


def _set_rng_state(state: Mapping, sampler: BatchSampler) -> None:
    torch.set_rng_state(state["torch_cpu"].cpu())
    sampler.set_state(state["sampler"])
    restore_cuda_rng_states(state.get("torch_cuda"))


def _to_float(v: Any) -> float:
    return float(v.detach().float().mean()) if isinstance(v, torch.Tensor) else float(v)


class FiniteGuard:
    """The NaN/inf check of the loss. ``every == 1``: ``after_loss`` reads the loss back (one host sync) and raises
    at once, before the update. ``every > 1``: it only records the first non-finite step and value on the loss's
    device; ``check()`` (called every ``every`` steps, and before every log row and checkpoint) reads them and
    raises. ``last_checkpoint`` is named in the error."""

    def __init__(self, every: int = 1):
        self.every = int(every)
        self.last_checkpoint: Path | None = None
        self._first: torch.Tensor | None = None  # first bad step (-1: none), on the loss's device
        self._value: torch.Tensor | None = None

    def after_loss(self, loss: torch.Tensor, step: int) -> None:
        """``step``: the 1-based step this loss belongs to."""
        if self.every == 1:
            value = float(loss.detach())
            if not math.isfinite(value):
                raise NonFiniteLossError(step, value, self.last_checkpoint)
            return
        v = loss.detach().float().reshape(())
        if self._first is None:
            self._first = torch.full((), -1, dtype=torch.long, device=v.device)
            self._value = torch.zeros((), dtype=torch.float32, device=v.device)
        hit = (~torch.isfinite(v)) & (self._first < 0)
        self._first.masked_fill_(hit, step)
        self._value = torch.where(hit, v, self._value)

    def due(self, step: int) -> bool:
        return self.every > 1 and step % self.every == 0

    def check(self) -> None:
        if self._first is None:
            return
        first = int(self._first)
        if first >= 0:
            raise NonFiniteLossError(first, float(self._value), self.last_checkpoint)


class LogAccumulator:
    """Interval sums of the logged values, kept as (device) tensors until ``means()`` reads them."""

    def __init__(self):
        self.sums: dict[str, torch.Tensor | float] = {}
        self.count = 0

    def add(self, logs: Mapping[str, Any]) -> None:
        for k, v in logs.items():
            v = v.detach().float().mean() if isinstance(v, torch.Tensor) else float(v)
            self.sums[k] = self.sums[k] + v if k in self.sums else v
        self.count += 1

    def means(self) -> dict[str, float]:
        return {k: _to_float(v) / self.count for k, v in self.sums.items()}

    def reset(self) -> None:
        self.sums, self.count = {}, 0


class TrainStep:
    """One optimisation step exactly as ``train`` runs it: draw a batch, ``speed.loss_function(module)``, the NaN
    guard, ``zero_grad``, ``backward``, optional gradient clipping, the Adam step, then the EMA update.
    ``step()`` returns ``(loss, logs)`` (``logs`` with ``loss`` first and ``grad_norm`` when clipping), tensors left
    on the device. ``bench.perf.train_speed`` times this object, so what it measures is what ``train`` does per step
    (less the per-interval logging and the checkpoints)."""

    def __init__(self, module: nn.Module, sampler: BatchSampler, optimizer: torch.optim.Optimizer,
                 config: TrainConfig, ema: EMA | None = None, guard: FiniteGuard | None = None, step: int = 0,
                 speed: Any = None):
        speed = PLAIN_STEP if speed is None else speed
        self.module, self.sampler, self.optimizer, self.config, self.ema = module, sampler, optimizer, config, ema
        self.guard = guard if guard is not None else FiniteGuard(speed.sync_every)
        self.loss_fn = speed.loss_function(module)
        self.params = [p for p in module.parameters()] if config.grad_clip_norm is not None else None
        self.step_count = int(step)

    def step(self) -> tuple[torch.Tensor, dict[str, Any]]:
        batch = self.sampler.sample()
        loss, logs = self.loss_fn(batch)
        self.guard.after_loss(loss, self.step_count + 1)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.params is not None:
            gn = torch.nn.utils.clip_grad_norm_(self.params, self.config.grad_clip_norm)
            logs = {**logs, "grad_norm": gn.detach()}
        self.optimizer.step()
        self.step_count += 1
        if self.ema is not None:
            self.ema.update(self.step_count)
        return loss, {"loss": loss.detach(), **logs}

    __call__ = step


def _truncate_metrics(path: Path, step: int) -> None:
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a crash
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, path)


def _tensorboard_writer(run_dir: Path):
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # noqa: BLE001 - optional dependency
        return None
    return SummaryWriter(log_dir=str(run_dir / "tensorboard"))


def train(
    module: nn.Module,
    data: Any,
    config: TrainConfig,
    run_dir: str | os.PathLike,
    meta: CheckpointMeta,
    *,
    extra_groups: Mapping[str, Any] | None = None,
    resume: bool = True,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    speed: Any = None,
) -> TrainResult:
    """Train ``module`` (already on the data's device) for ``config.steps`` total steps; ``speed``: how a step runs
    (None: ``PLAIN_STEP``); see the module docstring."""
    speed = PLAIN_STEP if speed is None else speed
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = run_dir / METRICS_FILE
    train_cfg = to_jsonable(config)
    for name in ("model", "ema"):
        if extra_groups and name in extra_groups:
            raise ValueError(f"extra group name {name!r} is reserved")

    sampler = BatchSampler(data, config.batch_size, seed=config.seed, non_blocking=speed.sync_every > 1)
    optimizer = speed.optimizer(module.parameters(), config.lr)
    ema = EMA(module, decay=config.ema_decay, update_every=config.ema_update_every,
              start_step=config.ema_start_step)

    step = 0
    resumed_from = None
    last_ckpt = latest_checkpoint(run_dir) if resume else None
    if last_ckpt is not None:
        device = next(iter(module.state_dict().values())).device
        ck = load_checkpoint(last_ckpt, expected=meta, map_location=device)
        saved_cfg = ck.config.get("train_config", {})
        diffs = [k for k in train_cfg if k not in RESUMABLE_CHANGES and saved_cfg.get(k) != train_cfg[k]]
        if diffs:
            k = diffs[0]
            raise CheckpointError(
                f"cannot resume from {last_ckpt}: train_config.{k} is {saved_cfg.get(k)!r} in the checkpoint but "
                f"{train_cfg[k]!r} now (changed fields: {', '.join('train_config.' + d for d in diffs)})"
            )
        module.load_state_dict(ck.group("model"))
        ema.load_state_dict(ck.group("ema"))
        optimizer.load_state_dict(ck.optimizer_state())
        speed.after_optimizer_load(optimizer)
        state = ck.training_state()
        _set_rng_state(state["rng"], sampler)
        step = resumed_from = int(state["step"])
        _truncate_metrics(metrics_path, step)
    else:
        torch.manual_seed(config.seed)

    def save() -> Path:
        groups = {"model": module, "ema": ema.state_dict(), **(extra_groups or {})}
        return save_run_checkpoint(
            run_dir, step, groups, meta, keep=config.keep_checkpoints,
            optimizer_state=optimizer.state_dict(),
            training_state={"step": step, "rng": _rng_state(sampler)},
            extra_config={"train_config": {**train_cfg, **to_jsonable(speed.record())}},
        )

    writer = _tensorboard_writer(run_dir)
    last_logs: dict[str, float] = {}
    if step >= config.steps:
        return TrainResult(step, last_ckpt, metrics_path, last_logs, ema, resumed_from)

    from tqdm.auto import tqdm

    module.train()
    guard = FiniteGuard(speed.sync_every)
    guard.last_checkpoint = last_ckpt
    runner = TrainStep(module, sampler, optimizer, config, ema=ema, guard=guard, step=step, speed=speed)
    acc = LogAccumulator()
    t_log = time.perf_counter()
    bar = tqdm(total=config.steps, initial=step, disable=not config.progress, desc=run_dir.name, dynamic_ncols=True)
    try:
        with open(metrics_path, "a") as mfile:
            while step < config.steps:
                _loss, logs = runner.step()
                step = runner.step_count
                acc.add(logs)
                bar.update(1)

                log_now = step % config.log_every == 0 or step == config.steps
                save_now = step % config.checkpoint_every == 0 or step == config.steps
                if log_now or save_now or guard.due(step):
                    guard.check()  # (sync_every > 1) nothing is logged or saved after a non-finite loss
                if log_now:
                    now = time.perf_counter()
                    count = acc.count
                    last_logs = acc.means()
                    row = {"step": step, **last_logs, "lr": optimizer.param_groups[0]["lr"],
                           "steps_per_s": count / max(now - t_log, 1e-9)}
                    mfile.write(json.dumps(row) + "\n")
                    mfile.flush()
                    if writer is not None:
                        for k, v in last_logs.items():
                            writer.add_scalar(f"train/{k}", v, step)
                    if on_log is not None:
                        on_log(step, last_logs)
                    bar.set_postfix(loss=f"{last_logs['loss']:.4g}")
                    acc.reset()
                    t_log = now

                if save_now:
                    last_ckpt = guard.last_checkpoint = save()
                    if step in config.keep_steps:
                        keep_checkpoint(last_ckpt, f"kept: step {step} is one of the run's keep_steps")
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    return TrainResult(step, last_ckpt, metrics_path, last_logs, ema, resumed_from)
