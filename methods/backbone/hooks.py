"""Sampling hooks of the diffusion process: inpainting (fixed entries) and classifier guidance (reward gradients).

`methods.backbone.diffusion.GaussianDiffusion.sample` applies them (a guide's gradient steps are ``Guidance.step``);
the order of operations is in its module docstring. Both act in normalised trajectory space,
``(batch, horizon, transition_dim)``.
"""
from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass
from typing import Union

import torch

# ---------------------------------------------------------------------------------------------------------------
# Inpainting
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class Inpaint:
    """Entries fixed during sampling: ``x = where(mask, values, x)``; mask/values broadcast to (B, H, D)."""

    mask: torch.Tensor  # bool
    values: torch.Tensor

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return torch.where(self.mask, self.values.to(x.dtype), x)


InpaintSpec = Union[Inpaint, tuple, Mapping, None]


def make_inpaint(spec: InpaintSpec, shape: tuple[int, int, int], device, dtype=torch.float32) -> Inpaint | None:
    """Build an ``Inpaint`` for trajectories of ``shape = (B, H, D)``.

    ``spec`` is one of
      * ``None``;
      * an ``Inpaint`` or a ``(mask, values)`` pair of tensors broadcastable to ``(B, H, D)``;
      * a dict ``{time_index: values}`` fixing the whole row (``values`` of shape ``(D,)`` or ``(B, D)``), or
        ``{time_index: (dims, values)}`` fixing only ``dims`` (a slice, list or index tensor; ``values`` of shape
        ``(len(dims),)`` or ``(B, len(dims))``). Negative time indices count from the end (``-1`` = last step),
        e.g. ``{0: (slice(action_dim, None), s0), -1: (slice(action_dim, None), goal)}``.
    """
    if spec is None:
        return None
    b, h, d = shape
    if isinstance(spec, Inpaint):
        mask, values = spec.mask, spec.values
    elif isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], torch.Tensor):
        mask, values = spec
    elif isinstance(spec, Mapping):
        mask = torch.zeros(b, h, d, dtype=torch.bool, device=device)
        values = torch.zeros(b, h, d, dtype=dtype, device=device)
        for t, item in spec.items():
            t = int(t)
            if not -h <= t < h:
                raise IndexError(f"inpaint time index {t} out of range for horizon {h}")
            if isinstance(item, tuple):
                dims, vals = item
            else:
                dims, vals = slice(None), item
            vals = torch.as_tensor(vals, device=device, dtype=dtype)
            idx = torch.arange(d, device=device)[dims]
            if vals.ndim == 1:
                vals = vals.expand(b, -1)
            if vals.shape != (b, idx.numel()):
                raise ValueError(
                    f"inpaint values at t={t} have shape {tuple(vals.shape)}, expected ({idx.numel()},) "
                    f"or ({b}, {idx.numel()})"
                )
            mask[:, t, idx] = True
            values[:, t, idx] = vals
    else:
        raise TypeError(f"unsupported inpaint spec of type {type(spec).__name__}")
    mask = torch.as_tensor(mask, device=device).bool()
    values = torch.as_tensor(values, device=device, dtype=dtype)
    try:
        torch.broadcast_shapes(mask.shape, (b, h, d))
        torch.broadcast_shapes(values.shape, (b, h, d))
    except RuntimeError as e:
        raise ValueError(f"inpaint mask/values do not broadcast to {shape}: {e}") from None
    return Inpaint(mask, values)


# ---------------------------------------------------------------------------------------------------------------
# Guidance
# ---------------------------------------------------------------------------------------------------------------
GUIDE_TARGETS = ("x0", "x_t", "mean")


@dataclass
class GuideContext:
    step: int  # 0 = first (noisiest) sampling step
    num_steps: int
    timestep: int  # diffusion timestep of this step (training-schedule index, K-1 ... 0)
    x_t: torch.Tensor  # current noisy sample (detached)
    x0: torch.Tensor | None  # current x0 prediction (detached); None when guiding on x_t before the network call
    target: str  # "x0", "x_t" or "mean": what the guide's first argument is


@dataclass(frozen=True)
class PureReward:
    """A reward stated as a pure function of the plan: ``fn(x, *args) -> (reward (B,), *aux)``. ``args`` are the
    tensors it reads besides ``x``; ``modules`` are the modules whose weights it reads and ``key`` names everything
    else it reads (settings), so a speed layer may compile ``fn`` once per input shapes, ``key`` and weights.
    ``on_aux`` receives the ``aux`` outputs of each evaluation (e.g. per-term rewards kept for the plan's info)."""

    fn: Callable[..., tuple[torch.Tensor, ...]]
    args: tuple[torch.Tensor, ...] = ()
    key: Hashable = None
    modules: tuple = ()  # torch.nn.Module entries (None skipped)
    on_aux: Callable[[tuple[torch.Tensor, ...]], None] | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = self.fn(x, *self.args)
        if self.on_aux is not None:
            self.on_aux(tuple(o.detach() for o in out[1:]))
        return out[0]


@dataclass
class Guidance:
    # reward per batch item, to maximise. None: ``pure``'s reward (which must then exist for every call)
    fn: Callable[[torch.Tensor, GuideContext], torch.Tensor] | None = None
    # the same reward as a pure function, where one exists for this call (None where ``fn`` must run, e.g. while a
    # guide still measures per-episode state): what a speed layer (``methods.accel.guide_graph``) compiles
    pure: Callable[[torch.Tensor, GuideContext], PureReward | None] | None = None
    scale: float = 1.0
    # "x0": gradient at the predicted x0, added to it; "x_t": at the noisy sample (Diffuser); "mean": at the posterior
    # mean mu of the reverse step, added to it: x_{t-1} ~ N(mu + scale * g, Sigma) (DexHandDiff Eq. 5, with
    # scale_by_variance for its Sigma)
    target: str = "x0"
    n_steps: int = 1
    scale_by_variance: bool = False
    clip_grad_value: float | None = None
    clip_grad_norm: float | None = None  # per batch item, L2 over the whole trajectory
    stop_grad_timestep: int = 0  # no guidance at diffusion timesteps t < this
    grad_mask: torch.Tensor | None = None  # bool/0-1, broadcastable to (B, H, D): entries the guide may move
    # per batch item, L2 over the trajectory, of the whole step (after scale and variance): the direction is kept
    max_step_norm: float | None = None
    # a faster route to ``(reward, d reward.sum() / dx)`` of the same reward, filled in by a speed layer (a captured
    # graph of ``pure``, methods.accel.guide_graph); it returns None where autograd should be used instead
    value_and_grad: Callable[[torch.Tensor, GuideContext], tuple[torch.Tensor, torch.Tensor] | None] | None = None
    # (x before, x after) -> x: applied after each step, e.g. moving every entry that encodes a guided quantity
    # with it (DexHandDiff's consistent goal encodings)
    post_step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None

    def __post_init__(self):
        if self.fn is None and self.pure is None:
            raise ValueError("a Guidance needs a reward: fn, pure, or both")
        if self.target not in GUIDE_TARGETS:
            raise ValueError(f"guidance target must be one of {', '.join(GUIDE_TARGETS)}, got {self.target!r}")
        if self.max_step_norm is not None and not self.max_step_norm > 0:
            raise ValueError(f"max_step_norm must be positive or None, got {self.max_step_norm}")

    def reward(self, x: torch.Tensor, ctx: GuideContext) -> torch.Tensor:
        """The reward of ``x``: ``fn`` where given, else ``pure``'s."""
        if self.fn is not None:
            return self.fn(x, ctx)
        pure = self.pure(x, ctx)
        if pure is None:
            raise ValueError("this Guidance has no fn and its pure reward is None for this call")
        return pure(x)

    def step(self, x: torch.Tensor, ctx: GuideContext, inp: Inpaint | None,
             variance: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``n_steps`` gradient steps on ``x`` (the sample of ``ctx.target``): the reward's gradient, zeroed where
        inpainted or outside ``grad_mask``, clipped, times ``variance`` when ``scale_by_variance``, times ``scale``,
        capped at ``max_step_norm``; inpainting re-applied after each. Returns the moved ``x`` and the last reward."""
        b = x.shape[0]
        reward = None
        for _ in range(self.n_steps):
            if ctx.target == "x_t":
                ctx.x_t = x.detach()
            elif ctx.target == "x0":
                ctx.x0 = x.detach()
            fast = self.value_and_grad(x, ctx) if self.value_and_grad is not None else None
            if fast is not None:
                reward, grad = fast
            else:
                with torch.enable_grad():
                    xg = x.detach().requires_grad_(True)
                    reward = self.reward(xg, ctx)
                    if reward.ndim == 0:
                        reward = reward.expand(b)
                    if reward.shape != (b,):
                        raise ValueError(f"guide must return a reward of shape ({b},), got {tuple(reward.shape)}")
                    (grad,) = torch.autograd.grad(reward.sum(), xg, allow_unused=True)
            if grad is None:
                grad = torch.zeros_like(x)
            if self.grad_mask is not None:
                grad = grad * self.grad_mask.to(grad.device, grad.dtype)
            if inp is not None:
                grad = grad.masked_fill(inp.mask, 0.0)
            if self.clip_grad_value is not None:
                grad = grad.clamp(-self.clip_grad_value, self.clip_grad_value)
            if self.clip_grad_norm is not None:
                norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12)
                grad = grad * (self.clip_grad_norm / norm).clamp(max=1.0).reshape(b, 1, 1)
            if self.scale_by_variance:
                grad = grad * variance
            step = self.scale * grad
            if self.max_step_norm is not None:
                norm = step.flatten(1).norm(dim=1).clamp_min(1e-12)
                step = step * (self.max_step_norm / norm).clamp(max=1.0).reshape(b, 1, 1)
            moved = x + step
            x = moved if self.post_step is None else self.post_step(x, moved)
            if inp is not None:
                x = inp.apply(x)
        return x, reward.detach()
