"""The diffusion process over trajectories, on diffusers' schedulers.

Everything here works in *normalised* trajectory space, ``(batch, horizon, transition_dim)``; which dimensions are
states or actions, and what a goal is, belongs to the planners.

Training
--------
A ``DDPMScheduler`` (``DiffusionConfig``: ``K = num_train_timesteps = 20``, the cosine ``squaredcos_cap_v2`` schedule
as in Diffuser, ``prediction_type`` ``"sample"`` (x0, the paper's choice) or ``"epsilon"``) defines the forward
process. ``GaussianDiffusion.compute_loss`` draws a timestep per item, noises the trajectory, optionally fixes
inpainted entries in the noisy input, drops the condition with probability ``cond_drop_prob`` (classifier-free
training) and returns a weighted MSE: ``mean(weights * (model_output - target) ** 2)`` with a per-(time, dim)
``loss_weights`` tensor (see ``make_loss_weights``: Diffuser's action weight on the first action, a discount over
time); inpainted entries carry no loss. Methods add terms through ``extra_losses`` (callables taking a
``LossContext`` and returning ``{name: scalar}``; each term is added to the total and logged).

Sampling
--------
``sample(..., sampler="ddpm" | "ddim" | "dpmsolver++", num_inference_steps=...)`` builds a fresh scheduler of that kind
from the *training* scheduler's betas (same K, schedule, clipping), so the three are swappable on one trained model.
At every step the network output is converted to a predicted x0 (CFG is applied to the raw outputs first) and the
scheduler is always stepped with that x0 (``prediction_type="sample"``), which is algebraically the same step for
epsilon models and gives one place where guidance and inpainting act on x0.

Order of operations per step ``i`` (timestep ``t``)::

    [guide on "x_t": x_t += scale * grad guide(x_t)]   (Diffuser-style: gradient at the noisy sample)
    x0 = predicted x0 (with CFG); clip to +-clip_sample_range if clip_sample; inpaint
    [guide on "x0" (default): x0 += scale * grad guide(x0); clip; inpaint]
    x_{t-1} = scheduler.step(x0, t, x_t); inpaint

and inpainting is applied once to the initial noise, so inpainted entries hold exactly in the output.

Classifier guidance (``Guidance``): ``fn(x, ctx) -> reward`` of shape ``(batch,)`` (to be *maximised*; an energy is a
negative reward). Its gradient w.r.t. the trajectory it is given (x0 by default) is taken with autograd (or comes,
with the reward, from the guide's ``value_and_grad`` where it offers one: a captured graph of the same function,
``methods.accel.guide_graph``). Entries that are inpainted or outside ``grad_mask`` are zeroed, the gradient is
optionally clipped (element-wise by value, then per batch item by L2 norm), optionally multiplied by the step's
posterior variance (``scale_by_variance``, the ``Sigma`` in ``mu + alpha * Sigma * g`` of the paper's Eq. 5; at the
last step, where it is zero, the variance of training step 1 is used, like Diffuser's clipped log variance), and
added ``scale`` times, ``n_steps`` times per diffusion step. The
guide sees the x0 prediction in *normalised* space: a planner whose energies live in physical units wraps it with
``normalizer.unnormalize`` (differentiable). ``ctx`` is a ``GuideContext`` (step index, number of steps, timestep,
x_t, predicted x0) so a guide can switch phases (DexHandDiff's pre/post-contact energies). No gradient flows through
the denoiser: guidance on x0 costs one guide evaluation, not a network backward pass. ``stop_grad_timestep``:
no guidance at diffusion timesteps below it (Diffuser's ``t_stopgrad``). Guides should put their own modules
(e.g. a BatchNorm dynamics model) in eval mode.

Classifier-free guidance (Decision Diffuser's convention): ``out = uncond + w * (cond - uncond)`` on the raw network
output, so ``w = 1`` is the conditional model and ``w = 0`` the unconditional one (both computed with a single
network pass, bit-identical to calling the model directly); other weights run both halves as one doubled batch.

Determinism: pass a ``torch.Generator``; it drives the initial noise and every scheduler noise draw (a CPU generator
works for a CUDA model: noise is drawn on the CPU and moved, so plans match across devices up to kernel numerics).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from methods.backbone.hooks import Guidance, GuideContext, Inpaint, InpaintSpec, make_inpaint

__all__ = [
    "DiffusionConfig",
    "GaussianDiffusion",
    "Guidance",
    "GuideContext",
    "Inpaint",
    "LossContext",
    "SampleOutput",
    "SAMPLERS",
    "make_inpaint",
    "make_loss_weights",
]

SAMPLERS = ("ddpm", "ddim", "dpmsolver++")
PREDICTION_TYPES = ("sample", "epsilon")


@dataclass
class DiffusionConfig:
    num_train_timesteps: int = 20
    beta_schedule: str = "squaredcos_cap_v2"  # diffusers' name for the cosine schedule (Diffuser's default)
    beta_start: float = 1e-4  # only for "linear" / "scaled_linear"
    beta_end: float = 2e-2
    prediction_type: str = "sample"  # "sample" (x0) or "epsilon"
    clip_sample: bool = True  # clip predicted x0 to +-clip_sample_range (data is in [-1, 1] under "limits")
    clip_sample_range: float = 1.0
    variance_type: str = "fixed_small"  # DDPM posterior variance
    cond_drop_prob: float = 0.0  # classifier-free training: probability of replacing cond by the null condition

    def __post_init__(self):
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(
                f"prediction_type {self.prediction_type!r} not supported; valid: {', '.join(PREDICTION_TYPES)}"
            )
        if not 0.0 <= self.cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {self.cond_drop_prob}")

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------------------
# Loss weights
# ---------------------------------------------------------------------------------------------------------------
def make_loss_weights(
    horizon: int, transition_dim: int, *, action_dim: int = 0, action_weight: float = 1.0,
    discount: float = 1.0, dim_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-(time, dim) loss weights ``(horizon, transition_dim)``.

    ``discount ** t`` over time times ``dim_weights`` over dimensions, and the first ``action_dim`` dimensions at
    ``t = 0`` (the action executed next, when actions come first in the transition) set to ``action_weight``
    (Diffuser uses 10)."""
    w = torch.ones(transition_dim) if dim_weights is None else torch.as_tensor(dim_weights, dtype=torch.float32)
    if w.shape != (transition_dim,):
        raise ValueError(f"dim_weights must have shape ({transition_dim},), got {tuple(w.shape)}")
    weights = (discount ** torch.arange(horizon, dtype=torch.float32))[:, None] * w[None, :]
    if action_dim:
        weights[0, :action_dim] = action_weight
    return weights


@dataclass
class SampleOutput:
    trajectory: torch.Tensor  # (B, H, D), normalised space
    trace: torch.Tensor | None = None  # (S + 1, B, H, D): initial noise, then x after each step
    x0_trace: torch.Tensor | None = None  # (S, B, H, D): x0 prediction used at each step (after guidance)
    guide_values: list[torch.Tensor] = field(default_factory=list)  # reward (B,) at each guided step


@dataclass
class LossContext:
    x0: torch.Tensor  # clean batch (B, H, D)
    x_t: torch.Tensor
    timesteps: torch.Tensor  # (B,)
    noise: torch.Tensor
    model_output: torch.Tensor
    pred_x0: torch.Tensor
    cond: torch.Tensor | None
    cond_mask: torch.Tensor | None
    batch: Any  # whatever was passed to ``loss``


ExtraLoss = Callable[[LossContext], Mapping[str, torch.Tensor]]


# ---------------------------------------------------------------------------------------------------------------
class GaussianDiffusion(nn.Module):
    """A denoiser ``model(x, timesteps, cond=None, cond_mask=None)`` plus the diffusion process around it."""

    def __init__(
        self,
        model: nn.Module,
        config: DiffusionConfig | None = None,
        loss_weights: torch.Tensor | None = None,
        extra_losses: list[ExtraLoss] | None = None,
    ):
        super().__init__()
        self.model = model
        self.config = config or DiffusionConfig()
        self.transition_dim = int(getattr(model, "transition_dim"))
        self.train_scheduler = DDPMScheduler(**self._scheduler_kwargs(), variance_type=self.config.variance_type)
        abar = self.train_scheduler.alphas_cumprod.to(torch.float32)
        self.register_buffer("alphas_cumprod", abar, persistent=False)
        if loss_weights is not None:
            loss_weights = torch.as_tensor(loss_weights, dtype=torch.float32)
            if loss_weights.ndim != 2 or loss_weights.shape[1] != self.transition_dim:
                raise ValueError(
                    f"loss_weights must be (horizon, {self.transition_dim}), got {tuple(loss_weights.shape)}"
                )
        self.register_buffer("loss_weights", loss_weights, persistent=False)
        self.extra_losses: list[ExtraLoss] = list(extra_losses or [])

    # ---- the speed layer's slots: `methods.accel` fills them, the core only reads them ----------------------------
    def set_accelerators(self, denoiser: Callable | None = None,
                         guide_wrapper: Callable[[Guidance], Guidance] | None = None) -> None:
        """What sampling runs instead of the plain parts (None: the module itself, and the guide as given):
        ``denoiser``, called like ``model`` in eval mode with gradients off (it may offer ``fixed_weights()``, a
        context for one sampling loop); ``guide_wrapper``, applied to each sampling call's ``Guidance``. Plain
        attributes, so neither enters the state dict. ``methods.accel.accelerate`` is how the harness sets them."""
        self.__dict__["_fast_denoiser"] = denoiser
        self.__dict__["_guide_wrapper"] = guide_wrapper

    def _denoiser(self):
        fast = self.__dict__.get("_fast_denoiser")
        if fast is None or self.training or torch.is_grad_enabled():
            return self.model
        return fast

    # ------------------------------------------------------------------------------------------------------------
    def _scheduler_kwargs(self) -> dict:
        c = self.config
        return dict(
            num_train_timesteps=c.num_train_timesteps, beta_schedule=c.beta_schedule,
            beta_start=c.beta_start, beta_end=c.beta_end,
        )

    def make_sampler(self, sampler: str = "ddpm", num_inference_steps: int | None = None):
        """A fresh scheduler of the named kind, timesteps set; shares the training betas and clipping."""
        k = self.config.num_train_timesteps
        n = k if num_inference_steps is None else int(num_inference_steps)
        if not 1 <= n <= k:
            raise ValueError(f"num_inference_steps must be in [1, {k}] (the training K), got {n}")
        # Timestep spacing: "trailing" (the first step is always t = K-1, i.e. pure noise, and n = K gives every
        # timestep once). diffusers' DPM-Solver default "linspace" repeats a timestep at n = K (a zero-length step:
        # NaN). diffusers' DDIM computes its previous timestep as t - K // n, which only matches the schedule when
        # n divides K, so DDIM refuses other step counts rather than silently ending short of x0.
        common = dict(self._scheduler_kwargs(), prediction_type="sample", timestep_spacing="trailing")
        c = self.config
        if sampler == "ddpm":
            sched = DDPMScheduler(**common, variance_type=c.variance_type, clip_sample=c.clip_sample,
                                  clip_sample_range=c.clip_sample_range)
        elif sampler == "ddim":
            if k % n:
                divisors = ", ".join(str(j) for j in range(1, k + 1) if k % j == 0)
                raise ValueError(
                    f"ddim needs num_inference_steps dividing K={k} (one of {divisors}), got {n}"
                )
            sched = DDIMScheduler(**common, clip_sample=c.clip_sample, clip_sample_range=c.clip_sample_range)
        elif sampler == "dpmsolver++":
            # x0 is clipped by us before the solver sees it (the solver itself has no clip_sample)
            sched = DPMSolverMultistepScheduler(**common, algorithm_type="dpmsolver++", solver_order=2)
        else:
            raise ValueError(f"unknown sampler {sampler!r}; valid samplers: {', '.join(SAMPLERS)}")
        # timesteps stay on the CPU and are passed to ``step`` as Python ints (the schedulers keep their
        # coefficient tables on the CPU; 0-d CPU tensors combine with CUDA tensors)
        sched.set_timesteps(n)
        return sched

    # ------------------------------------------------------------------------------------------------------------
    def _abar(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.alphas_cumprod.to(x.device)[t].to(x.dtype).reshape(-1, *([1] * (x.ndim - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        abar = self._abar(t, x0)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def to_x0(self, model_output: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if self.config.prediction_type == "sample":
            return model_output
        abar = self._abar(t, x_t)
        return (x_t - (1 - abar).sqrt() * model_output) / abar.sqrt()

    def network(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None, cfg_weight: float | None = None,
    ) -> torch.Tensor:
        """Raw network output at timesteps ``t`` (B,), with classifier-free guidance when ``cfg_weight`` is set
        (then ``cond_mask`` is ignored: the conditional half uses ``cond`` for every row, the other the null)."""
        model = self._denoiser()
        if cfg_weight is None or cond is None:
            return model(x, t, cond=cond, cond_mask=cond_mask) if cond is not None else model(x, t)
        w = float(cfg_weight)
        if w == 1.0:
            return model(x, t, cond=cond)
        if w == 0.0:
            return model(x, t, cond=None)
        b = x.shape[0]
        keep = torch.cat([torch.ones(b, dtype=torch.bool, device=x.device),
                          torch.zeros(b, dtype=torch.bool, device=x.device)])
        out = model(torch.cat([x, x]), torch.cat([t, t]), cond=torch.cat([cond, cond]), cond_mask=keep)
        out_c, out_u = out.chunk(2)
        return out_u + w * (out_c - out_u)

    # ------------------------------------------------------------------------------------------------------------
    # Training
    # ------------------------------------------------------------------------------------------------------------
    def compute_loss(
        self, x0: torch.Tensor, cond: torch.Tensor | None = None, inpaint: InpaintSpec = None, *,
        timesteps: torch.Tensor | None = None, noise: torch.Tensor | None = None, batch: Any = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        b, h, d = x0.shape
        if d != self.transition_dim:
            raise ValueError(f"batch has transition dim {d}, model expects {self.transition_dim}")
        dev = x0.device
        if timesteps is None:
            timesteps = torch.randint(0, self.config.num_train_timesteps, (b,), device=dev)
        if noise is None:
            noise = torch.randn_like(x0)
        inp = make_inpaint(inpaint, (b, h, d), dev, x0.dtype)
        x_t = self.q_sample(x0, timesteps, noise)
        if inp is not None:
            x_t = inp.apply(x_t)
        cond_mask = None
        if cond is not None and self.config.cond_drop_prob > 0:
            cond_mask = torch.rand(b, device=dev) >= self.config.cond_drop_prob
        out = self.network(x_t, timesteps, cond, cond_mask)
        target = x0 if self.config.prediction_type == "sample" else noise
        err = (out - target) ** 2
        if self.loss_weights is not None:
            if self.loss_weights.shape[0] != h:
                raise ValueError(f"loss_weights are for horizon {self.loss_weights.shape[0]}, batch has {h}")
            err = err * self.loss_weights.to(err.dtype)
        if inp is not None:
            err = err.masked_fill(inp.mask.expand(b, h, d), 0.0)
        diff_loss = err.mean()
        logs = {"diffusion_loss": diff_loss.detach()}
        total = diff_loss
        if self.extra_losses:
            ctx = LossContext(x0, x_t, timesteps, noise, out, self.to_x0(out, x_t, timesteps), cond, cond_mask, batch)
            for fn in self.extra_losses:
                for name, value in fn(ctx).items():
                    total = total + value
                    logs[name] = value.detach()
        logs["loss"] = total.detach()
        return total, logs

    def loss(self, batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training-loop entry: ``batch`` is a ``(B, H, D)`` tensor or a dict with ``x`` and optional ``cond``,
        ``inpaint``."""
        if isinstance(batch, torch.Tensor):
            return self.compute_loss(batch, batch=batch)
        return self.compute_loss(batch["x"], batch.get("cond"), batch.get("inpaint"), batch=batch)

    # ------------------------------------------------------------------------------------------------------------
    # Sampling
    # ------------------------------------------------------------------------------------------------------------
    def _posterior_variance(self, timesteps: torch.Tensor, i: int, dtype) -> float:
        abar = self.alphas_cumprod
        t = int(timesteps[i])
        prev = int(timesteps[i + 1]) if i + 1 < len(timesteps) else -1
        a_t = abar[t]
        a_prev = abar[prev] if prev >= 0 else torch.ones((), device=abar.device)
        var = (1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)
        if float(var) <= 0.0:  # last step: use training step 1's posterior variance (Diffuser's clipped log var)
            var = (1 - abar[0]) / (1 - abar[1]) * (1 - abar[1] / abar[0]) if len(abar) > 1 else 1 - abar[0]
        return float(var)

    @staticmethod
    def _posterior_mean(sched, sampler: str, x0: torch.Tensor, x_t: torch.Tensor, t: int, prev: torch.Tensor,
                        eta: float) -> torch.Tensor:
        """The mean of the reverse step the scheduler just sampled (``prev`` = this mean + noise)."""
        if sampler != "ddpm":  # DDIM with eta = 0 and DPM-Solver++ are deterministic: the sample is the mean
            if sampler == "ddim" and eta:
                raise ValueError("guidance on the posterior mean needs a deterministic DDIM (eta = 0)")
            return prev
        # diffusers' DDPM posterior mean (Ho et al. Eq. 7) over the scheduler's own (possibly strided) timesteps
        prev_t = int(sched.previous_timestep(t))
        abar = sched.alphas_cumprod
        a_t = abar[t]
        a_prev = abar[prev_t] if prev_t >= 0 else sched.one
        alpha, beta = a_t / a_prev, 1 - a_t / a_prev
        c_x0 = (a_prev ** 0.5) * beta / (1 - a_t)
        c_xt = (alpha ** 0.5) * (1 - a_prev) / (1 - a_t)
        return c_x0.to(x0) * x0 + c_xt.to(x0) * x_t

    @torch.no_grad()
    def sample(
        self,
        batch_size: int,
        horizon: int,
        *,
        sampler: str = "ddpm",
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        inpaint: InpaintSpec = None,
        guide: Guidance | Callable | None = None,
        guide_scale: float = 1.0,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        cfg_weight: float | None = None,
        eta: float = 0.0,
        return_trace: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> SampleOutput:
        """Draw ``batch_size`` trajectories of ``horizon`` steps (normalised space).

        ``guide`` is a ``Guidance`` or a bare callable ``fn(x0, ctx) -> (B,)`` used with ``guide_scale``;
        ``cfg_weight`` switches on classifier-free guidance (needs ``cond``); ``eta`` is DDIM's noise level."""
        if hasattr(self.model, "check_horizon"):
            self.model.check_horizon(horizon)
        if device is None:
            device = self.alphas_cumprod.device
        device = torch.device(device)
        shape = (batch_size, horizon, self.transition_dim)
        if guide is not None and not isinstance(guide, Guidance):
            guide = Guidance(fn=guide, scale=guide_scale)
        wrap = self.__dict__.get("_guide_wrapper")
        if guide is not None and wrap is not None:
            guide = wrap(guide)
        if cond is not None:
            cond = cond.to(device, dtype)
        sched = self.make_sampler(sampler, num_inference_steps)
        timesteps = sched.timesteps
        n = len(timesteps)
        inp = make_inpaint(inpaint, shape, device, dtype)
        clip = self.config.clip_sample
        lim = self.config.clip_sample_range

        x = randn_tensor(shape, generator=generator, device=device, dtype=dtype)
        if inp is not None:
            x = inp.apply(x)
        trace = [x] if return_trace else None
        x0_trace = [] if return_trace else None
        guide_values: list[torch.Tensor] = []
        step_kwargs: dict[str, Any] = {"generator": generator}
        if sampler == "ddim":
            step_kwargs["eta"] = eta

        loop = getattr(self._denoiser(), "fixed_weights", None)  # e.g. a traced denoiser checks its weights once
        with loop() if loop is not None else contextlib.nullcontext():
            for i, t in enumerate(timesteps):
                t_int = int(t)
                t_batch = torch.full((batch_size,), t_int, device=device, dtype=torch.long)
                guided = guide is not None and t_int >= guide.stop_grad_timestep
                var = self._posterior_variance(timesteps, i, dtype) if guided and guide.scale_by_variance else 1.0
                if guided and guide.target == "x_t":
                    ctx = GuideContext(i, n, t_int, x.detach(), None, "x_t")
                    x, r = guide.step(x, ctx, inp, var)
                    guide_values.append(r)
                out = self.network(x, t_batch, cond, cond_mask, cfg_weight)
                x0 = self.to_x0(out, x, t_batch)
                if clip:
                    x0 = x0.clamp(-lim, lim)
                if inp is not None:
                    x0 = inp.apply(x0)
                if guided and guide.target == "x0":
                    ctx = GuideContext(i, n, t_int, x.detach(), x0.detach(), "x0")
                    x0, r = guide.step(x0, ctx, inp, var)
                    guide_values.append(r)
                    if clip:
                        x0 = x0.clamp(-lim, lim)
                    if inp is not None:
                        x0 = inp.apply(x0)
                prev = sched.step(x0, t_int, x, **step_kwargs).prev_sample
                if guided and guide.target == "mean":  # Eq. 5: x_{t-1} = mu + step(mu) + sigma z = prev + step(mu)
                    mu = self._posterior_mean(sched, sampler, x0, x, t_int, prev, eta)
                    ctx = GuideContext(i, n, t_int, x.detach(), x0.detach(), "mean")
                    mu_guided, r = guide.step(mu, ctx, inp, var)
                    prev = prev + (mu_guided - mu)
                    guide_values.append(r)
                x = prev
                if inp is not None:
                    x = inp.apply(x)
                if return_trace:
                    trace.append(x)
                    x0_trace.append(x0)

        return SampleOutput(
            trajectory=x,
            trace=torch.stack(trace) if return_trace else None,
            x0_trace=torch.stack(x0_trace) if return_trace else None,
            guide_values=guide_values,
        )
