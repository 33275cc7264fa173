"""The speed layer: faster ways to run what a planner states once, applied from outside.

A planner states its denoiser (a ``GaussianDiffusion``'s network) and its guide's reward (``Guidance.fn`` /
``Guidance.pure``) once, and samples with them eagerly. Nothing in ``methods/backbone``, ``methods/guidance`` or the
planner modules imports this package; the harness (``bench.evaluation.cell.prepare``, ``bench.run``, the sweep
worker, the timing modules) calls ``accelerate`` on a built planner, which fills the diffusion's two slots
(``GaussianDiffusion.set_accelerators``):

* the denoiser backend (``denoiser.py``): ``jit`` (default, bitwise eager's on the CPU), ``eager``, ``gemm`` (the
  U-Net time-major, the frozen ``time_major.TimeMajorUnet``, other denoisers layer by layer in ``gemm_conv.py``;
  float-rounding equal) or ``inductor``;
* the guide backend (``guide_graph.py``): ``graph`` (default; a guide's ``pure`` reward and gradient as one captured
  graph, bitwise autograd's on the CPU) or ``eager``.

Training has speed options of its own (``train.SpeedOptions``: Adam kernels, ``torch.compile``, the trainable
``time_major.TimeMajorUnet``). The harness hands them to the plain training loop (``methods.training.train(...,
speed=...)``), which imports nothing of this package either.

The defaults are bitwise the plain planner's plans, so a planner used without this layer plans the same, only
slower; ``gemm`` and ``inductor`` are named options whose cells get keys of their own (``bench.sweep.plan``).
"""
from __future__ import annotations

from torch import nn

from methods.accel import denoiser as _denoiser
from methods.accel import guide_graph as _guide_graph

DENOISERS = _denoiser.BACKENDS
GUIDES = _guide_graph.BACKENDS


def _diffusions(planner: nn.Module) -> list:
    from methods.backbone import GaussianDiffusion

    return [m for m in planner.modules() if isinstance(m, GaussianDiffusion)]


def accelerate(planner: nn.Module, *, denoiser: str | None = None, guide: str | None = None) -> nn.Module:
    """Install the denoiser and guide backends on every ``GaussianDiffusion`` of ``planner`` (None: the defaults,
    ``jit`` and ``graph``); returns the planner. A planner without a diffusion model accepts no denoiser name."""
    diffusions = _diffusions(planner)
    if not diffusions and denoiser is not None:
        raise ValueError(f"{type(planner).__name__} has no denoiser, so no denoiser backend ({denoiser!r}) applies")
    den = _denoiser.default_backend() if denoiser is None else denoiser
    if den not in DENOISERS:
        raise ValueError(f"unknown denoiser backend {den!r}; valid: {', '.join(DENOISERS)}")
    guide = _guide_graph.check_backend(guide)
    # one graph cache per planner, kept across backend changes; plain attributes, out of the state dict (a deep copy
    # of the planner copies the wrapper once, with an empty cache)
    wrapper = planner.__dict__.get("_accel_guide")
    if wrapper is None:
        wrapper = planner.__dict__["_accel_guide"] = _guide_graph.GraphGuide(getattr(planner, "method_id", "guide"))
    for d in diffusions:
        d.set_accelerators(_denoiser.make_backend(den, d.model), wrapper if guide == "graph" else None)
    planner.__dict__["_accel_backends"] = {"denoiser": den if diffusions else None, "guide": guide}
    return planner


def effective_backends(planner: nn.Module, device: str = "cpu") -> dict:
    """What actually runs on `device`: ``backends(planner)``, with the ``graph`` guide reported as ``eager`` off
    the CPU (``GraphGuide`` falls back to autograd for CUDA inputs)."""
    got = backends(planner)
    if got.get("guide") == "graph" and str(device) != "cpu":
        got["guide"] = "eager"
    return got


def guide_graphs(planner: nn.Module):
    """The planner's captured guide graphs (a ``guide_graph.GuideGraphs``; None before ``accelerate``)."""
    wrapper = planner.__dict__.get("_accel_guide")
    return None if wrapper is None else wrapper.graphs


def backends(planner: nn.Module) -> dict:
    """``{"denoiser": name | None, "guide": name}`` as ``accelerate`` set them; a planner it never saw runs eagerly
    (``denoiser`` None where the planner has no diffusion model)."""
    got = planner.__dict__.get("_accel_backends")
    if got is not None:
        return dict(got)
    return {"denoiser": "eager" if _diffusions(planner) else None, "guide": "eager"}


__all__ = ["DENOISERS", "GUIDES", "accelerate", "backends", "effective_backends", "guide_graphs"]
