"""Speed options of the training loop: ``SpeedOptions``, how fast a step runs, never what is trained (beyond float
round-off).

The plain loop (``methods.training.train``) knows nothing of them: it runs a step with a ``speed`` object of five
members (``optimizer``, ``after_optimizer_load``, ``loss_function``, ``sync_every``, ``record``), by default
``methods.training.PLAIN_STEP`` (Adam, the eager loss, the NaN check every step). A ``SpeedOptions`` is such an
object; the harness (``bench.presets.Preset.train_speed``, ``bench.evaluation.cell.train_or_load``) hands it to the
loop, which writes ``record()`` beside the training config in every checkpoint (so a checkpoint names the options
it was trained with, as when they were ``TrainConfig`` fields). Measured by ``python -m bench.perf.train_speed``
(see that module for numbers).

* ``adam_impl`` (default ``"default"``): ``"default"`` is ``torch.optim.Adam(params, lr)`` as always (the
  for-loop kernel on CPU, foreach on CUDA); ``"foreach"`` sets ``foreach=True`` (multi-tensor kernels; bit-identical
  to the default on CPU); ``"fused"`` sets ``fused=True`` (one fused kernel per parameter group, CPU and CUDA;
  differs from the default by float round-off).
* ``compile`` (default False): ``torch.compile`` of the module's ``loss`` (the forward, and its backward through
  AOTAutograd) with ``dynamic=False``. With the inductor backend the random ops of the loss (timesteps, noise,
  condition dropout) run as the eager kernels (``fallback_random=True``), so the compiled loss draws exactly what the
  eager one draws from the same global RNG: same batches, same noise, losses equal to float tolerance, and resume
  stays exact. The first step pays the compilation (minutes for the paper-size U-Net on a busy 2-core CPU; the
  inductor cache makes later runs faster). Dynamo keeps a few compiled versions per loss function and module
  instance (``torch._dynamo.config.cache_size_limit``), beyond which it runs eagerly.
* ``compile_backend`` (default ``"inductor"``): the ``torch.compile`` backend; ``"aot_eager"`` traces without code
  generation (seconds, bit-identical to eager on CPU: for tests and debugging).
* ``compile_mode`` (default None): ``torch.compile``'s ``mode`` (``"reduce-overhead"`` = CUDA graphs,
  ``"max-autotune"``, ...); None: the default mode.
* ``unet_layout`` (default ``"channels_first"``): ``"time_major"`` runs every ``TemporalUnet`` of the module
  through ``methods.accel.time_major`` while the loss is computed: the same parameters and function, with the
  deep, short convolutions as matrix products and a one-exponential Mish. On a 2-core AMD EPYC at batch 256 a
  paper-size step runs 1.45-1.9x faster (DexHandDiff least: its dynamics MLP is unchanged); losses equal eager's to
  float round-off (not bit for bit). Meant for CPUs (on CUDA it launches many small kernels instead of one
  convolution). It compiles as one graph, and with ``compile`` on top the three baselines ran 1.70-2.06x eager
  (inductor fuses GroupNorm, FiLM and Mish along the contiguous channels); DexHandDiff gained nothing more.
  ``bench.run --unet-layout`` and ``bench.sweep --unet-layout`` choose it (a sweep passes it to its workers).
* ``sync_every`` (default 1): how often the loop reads a value back from the device. 1: every step, as always -- the
  loss is checked for NaN/inf *before* the optimiser step. N > 1: the check is accumulated on the device and read
  every N steps (and before every log row and checkpoint), and batch indices travel to a CUDA device through pinned
  memory without blocking; a non-finite loss still raises ``NonFiniteLossError`` naming the first bad step and no
  checkpoint is ever written after it, but the in-memory weights have taken up to N - 1 more (non-finite) steps by
  then. Bit-identical on CPU and no faster there (nothing to wait for); meant for GPUs.

None of them is a ``TrainConfig`` field: they are out of the resume check and of a preset's checkpoint key
(``bench.presets.Preset.key``), so a model trained with them is the same model (same key) as one
trained without, and a run may be resumed with other speed options. Bit-exact resume (N steps + resume to 2N ==
2N steps) holds when the speed options are the same on both sides (same kernels); across a change of options the
continuation agrees to float tolerance only.

Not options, because measuring showed nothing to gain (``bench.perf.train_speed --profile``): batch gathering (one
index per step, ~1 ms of a ~1 s CPU step), the EMA (every 10 steps, <0.1%), logging (interval means accumulated on
the device, read once per ``log_every``), channels-last 2-D convolutions alone (oneDNN is as slow on them as on
the 1-D ones; ``unet_layout`` takes the layout and replaces the slow convolutions).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch

from methods.accel import time_major

__all__ = [
    "ADAM_IMPLS",
    "COMPILE_MODES",
    "SPEED_OPTIONS",
    "UNET_LAYOUTS",
    "SpeedOptions",
    "check_speed_options",
    "loss_function",
    "make_optimizer",
    "set_adam_impl",
    "speed_options",
    "with_speed_options",
]

ADAM_IMPLS = ("default", "foreach", "fused")
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
UNET_LAYOUTS = time_major.LAYOUTS


@dataclass(frozen=True)
class SpeedOptions:
    """How the training loop runs a step (see the module docstring); the defaults are the plain eager loop. Also
    the step object ``methods.training.train`` takes as ``speed``."""

    adam_impl: str = "default"  # "default" | "foreach" | "fused"
    compile: bool = False  # torch.compile the module's loss (and its backward)
    compile_backend: str = "inductor"
    compile_mode: str | None = None
    sync_every: int = 1  # read the NaN check back from the device every N steps (1: before every update)
    unet_layout: str = "channels_first"  # "time_major": the faster CPU path of methods.accel.time_major

    def __post_init__(self):
        check_speed_options(self)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ---- the step object of methods.training.train
    def optimizer(self, params: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
        return make_optimizer(params, lr, self.adam_impl)

    def after_optimizer_load(self, optimizer: torch.optim.Optimizer) -> None:
        set_adam_impl(optimizer, self.adam_impl)  # the saved run may have used another kernel

    def loss_function(self, module: torch.nn.Module) -> Callable:
        return loss_function(module, self)

    def record(self) -> dict[str, Any]:
        """What a checkpoint's ``train_config`` records of how the run went (beside the training config)."""
        return self.as_dict()


# the option names, in the order checkpoints record them
SPEED_OPTIONS = tuple(f.name for f in dataclasses.fields(SpeedOptions))


def check_speed_options(options: Any) -> None:
    """Validate speed options (cheap: no torch._dynamo import). ``ValueError`` names the field and the valid
    values."""
    if options.adam_impl not in ADAM_IMPLS:
        raise ValueError(f"adam_impl must be one of {', '.join(ADAM_IMPLS)}, got {options.adam_impl!r}")
    if not isinstance(options.compile, bool):
        raise ValueError(f"compile must be True or False, got {options.compile!r}")
    if options.compile_mode not in COMPILE_MODES:
        valid = ", ".join(repr(m) for m in COMPILE_MODES)
        raise ValueError(f"compile_mode must be one of {valid}, got {options.compile_mode!r}")
    if not isinstance(options.compile_backend, str) or not options.compile_backend:
        raise ValueError(f"compile_backend must be a torch.compile backend name, got {options.compile_backend!r}")
    if options.unet_layout not in UNET_LAYOUTS:
        raise ValueError(f"unet_layout must be one of {', '.join(UNET_LAYOUTS)}, got {options.unet_layout!r}")
    if isinstance(options.sync_every, bool) or not isinstance(options.sync_every, int) or options.sync_every < 1:
        raise ValueError(f"sync_every must be an integer >= 1, got {options.sync_every!r}")


def _check_backend(name: str) -> None:
    import torch._dynamo

    valid = sorted(set(torch._dynamo.list_backends(exclude_tags=())) | {"inductor", "eager", "aot_eager"})
    if name not in valid:
        raise ValueError(f"compile_backend {name!r} is not a torch.compile backend; valid: {', '.join(valid)}")


def speed_options(options: SpeedOptions | None) -> dict[str, Any]:
    """The speed options as a dict (None: the defaults)."""
    return (options or SpeedOptions()).as_dict()


def with_speed_options(options: SpeedOptions | None, **changes: Any) -> SpeedOptions:
    """``options`` (None: the defaults) with the named options changed; an unknown name (or a training field such
    as ``lr``) raises ``ValueError`` listing the valid names."""
    unknown = [k for k in changes if k not in SPEED_OPTIONS]
    if unknown:
        raise ValueError(f"unknown speed option(s) {', '.join(map(repr, unknown))}; valid: {', '.join(SPEED_OPTIONS)}")
    return dataclasses.replace(options or SpeedOptions(), **changes)


# ---------------------------------------------------------------------------------------------------------------
def make_optimizer(params: Iterable[torch.nn.Parameter], lr: float, adam_impl: str = "default") -> torch.optim.Adam:
    """Adam at ``lr`` with the kernel ``adam_impl`` names (``"default"``: exactly the plain loop's call)."""
    if adam_impl == "foreach":
        return torch.optim.Adam(params, lr=lr, foreach=True)
    if adam_impl == "fused":
        return torch.optim.Adam(params, lr=lr, fused=True)
    return torch.optim.Adam(params, lr=lr)


def set_adam_impl(optimizer: torch.optim.Optimizer, impl: str) -> None:
    """Re-apply ``impl`` after ``optimizer.load_state_dict`` (which copies the *saved* run's ``foreach``/``fused``
    flags into the param groups), and put the ``step`` counters where that kernel wants them: on the parameter's
    device for ``fused``, on the CPU otherwise (as Adam creates them). The counters hold integers, exact in
    float32, so moving them changes nothing."""
    if impl not in ADAM_IMPLS:
        raise ValueError(f"adam_impl must be one of {', '.join(ADAM_IMPLS)}, got {impl!r}")
    fused = impl == "fused"
    for group in optimizer.param_groups:
        group["foreach"] = True if impl == "foreach" else None
        group["fused"] = True if fused else None
        for p in group["params"]:
            state = optimizer.state.get(p)
            if state and isinstance(state.get("step"), torch.Tensor) and not group.get("capturable", False):
                state["step"] = state["step"].to(p.device if fused else "cpu", torch.float32)


def loss_function(module: torch.nn.Module, config: SpeedOptions) -> Callable:
    """``module.loss``, ``torch.compile``-d when ``config.compile``, run with ``config.unet_layout`` (see the module
    docstring)."""
    loss = _compiled_loss(module, config)
    if config.unet_layout == "channels_first":
        return loss

    def loss_with_layout(*args, **kwargs):
        with time_major.enabled(module, config.unet_layout):
            return loss(*args, **kwargs)

    return loss_with_layout


def _compiled_loss(module: torch.nn.Module, config: Any) -> Callable:
    if not config.compile:
        return module.loss
    _check_backend(config.compile_backend)
    kwargs: dict[str, Any] = {"backend": config.compile_backend, "dynamic": False}
    if config.compile_backend == "inductor":
        from torch._inductor import list_mode_options

        # eager random kernels inside the graph: the same draws as the eager loss from the same RNG state
        kwargs["options"] = {**list_mode_options(config.compile_mode or "default"), "fallback_random": True}
    elif config.compile_mode is not None:
        kwargs["mode"] = config.compile_mode
    return torch.compile(module.loss, **kwargs)
