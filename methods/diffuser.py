"""Diffuser (Janner et al., "Planning with Diffusion for Flexible Behavior Synthesis", ICML 2022), as the DexHandDiff
paper runs it for these tasks: diffusion over *states only*, actions from an inverse dynamics model.

Model: a temporal U-Net denoises normalised state trajectories ``tau = (s_0, ..., s_{H-1})``, trained with the x0
objective ``E || tau^0 - f_theta(tau^i, i) ||^2`` (K = 20, cosine schedule) and ``s_0`` inpainted (Diffuser's
``apply_conditioning``: the current state is given, not predicted). ``a_t = f_phi(s_t, s_{t+1})`` is trained in the
same loss on the same windows (``methods.common.StateDiffusionPlanner``).

Goal, two registered variants of this one module (``goal_mode``):

* ``"guide"`` (id ``diffuser``): classifier guidance (DexHandDiff Eq. 5, ``mu + alpha Sigma g`` with
  ``g = grad_tau J(tau)``): the reward ``J`` is ``problem.goal_energy`` of the *unnormalised* predicted states
  (``Normalizer.unnormalize`` is differentiable, so ``g`` is taken through it), ``alpha`` is
  ``problem.guidance_scale`` unless ``guidance_scale`` overrides it, and ``Sigma`` is the step's posterior variance
  (``scale_by_variance``). The gradient is applied to the predicted x0 (the backbone's default for x0 models; set
  ``guide_target="mean"`` for the gradient at Eq. 5's posterior mean, ``"x_t"`` for Janner's at the noisy
  sample). The inpainted ``s_0`` receives no gradient.
* ``"inpaint"`` (id ``diffuser_inpaint``): no guidance; the goal dims ``problem.goal_inpaint(goal)`` are fixed in
  the *final* planned state (normalised with the state normaliser), next to ``s_0`` -- Diffuser's maze2d
  start/goal conditioning. Training inpaints the same dims of each window's last state with their data values, so
  the model learns ``p(tau | s_0, goal dims of s_{H-1})``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from methods.backbone import Guidance, PureReward
from methods.backbone.hooks import GUIDE_TARGETS
from methods.base import Plan, PlanningProblem
from methods.common import (
    StateDiffusionConfig,
    StateDiffusionPlanner,
    batch_inputs,
    goal_inpaint_entry,
    model_device,
    resolve_horizon,
)

__all__ = ["DiffuserConfig", "Diffuser", "GOAL_MODES"]

GOAL_MODES = ("guide", "inpaint")


@dataclass(frozen=True)
class DiffuserConfig(StateDiffusionConfig):
    goal_mode: str = "guide"  # "guide": reward-gradient guidance; "inpaint": goal dims fixed at the last step
    guidance_scale: float | None = None  # alpha; None: problem.guidance_scale (the paper's {500, 1000, 2000})
    guide_target: str = "x0"  # at the predicted x0 (default), the step's posterior mean ("mean", Eq. 5) or x_t (Janner)
    scale_by_variance: bool = True  # the Sigma in mu + alpha Sigma g
    n_guide_steps: int = 1  # gradient steps per denoising step (Janner's repo: 2 at scale 0.1, on x_t)
    guide_clip_grad_norm: float | None = None
    stop_grad_timestep: int = 0  # no guidance at diffusion timesteps below this (Janner's t_stopgrad)

    def __post_init__(self):
        super().__post_init__()
        if self.goal_mode not in GOAL_MODES:
            raise ValueError(f"goal_mode must be one of {', '.join(GOAL_MODES)}, got {self.goal_mode!r}")
        if self.guide_target not in GUIDE_TARGETS:
            raise ValueError(f"guide_target must be one of {', '.join(GUIDE_TARGETS)}, got {self.guide_target!r}")


class Diffuser(StateDiffusionPlanner):
    method_id = "diffuser"
    Config = DiffuserConfig

    def __init__(self, config: DiffuserConfig, problem: PlanningProblem):
        super().__init__(config, problem)
        self.goal_dims: list[int] = []
        if config.goal_mode == "inpaint":
            dims, _ = problem.goal_inpaint(torch.zeros(1, problem.goal_dim))
            self.goal_dims = [int(d) for d in dims]
            if not self.goal_dims:
                raise ValueError(f"task {problem.task_id}: goal_inpaint names no state dims to inpaint")

    # ---- training: s_0 given; in "inpaint" mode also the goal dims of the window's last state ------------------
    def train_inpaint(self, batch):
        spec = {0: batch["s"][:, 0]}
        if self.config.goal_mode == "inpaint":
            spec[-1] = (self.goal_dims, batch["s"][:, -1, self.goal_dims])
        return spec

    # ---- inference ------------------------------------------------------------------------------------------
    @property
    def alpha(self) -> float:
        c = self.config
        return float(self.problem.guidance_scale if c.guidance_scale is None else c.guidance_scale)

    def guidance(self, goal: torch.Tensor, scale: float | None = None) -> Guidance:
        """``J(tau) = problem.goal_energy(unnormalize(tau), goal)`` as a backbone ``Guidance``, for one plan."""
        problem, norm = self.problem, self.state_normalizer

        def goal_reward(x: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor]:
            return (problem.goal_energy(norm.unnormalize(x), goal),)

        reward = PureReward(goal_reward, (goal,), key="goal_energy", modules=(norm,))
        c = self.config
        return Guidance(
            pure=lambda x, ctx: reward,
            scale=self.alpha if scale is None else float(scale), target=c.guide_target,
            n_steps=c.n_guide_steps, scale_by_variance=c.scale_by_variance, clip_grad_norm=c.guide_clip_grad_norm,
            stop_grad_timestep=c.stop_grad_timestep,
        )

    def plan(self, obs, goal, *, history=None, sampler: str = "ddpm", steps: int | None = None,
             generator: torch.Generator | None = None, horizon: int | None = None,
             guidance_scale: float | None = None) -> Plan:
        """``guidance_scale`` (keyword, ``"guide"`` mode only) overrides alpha for this call; 0 = unguided."""
        out_device = obs.device if isinstance(obs, torch.Tensor) else None
        obs, goal = batch_inputs(obs, goal, self.problem, model_device(self))
        h = resolve_horizon(horizon, self.config.plan_horizon, self.config.horizon, self.diffusion.model)
        inpaint = self.current_state_inpaint(obs)
        exact = []
        guide = None
        info = {"goal_mode": self.config.goal_mode}
        if self.config.goal_mode == "guide":
            scale = self.alpha if guidance_scale is None else float(guidance_scale)
            guide = self.guidance(goal, scale) if scale != 0.0 else None
            info["guidance_scale"] = scale
        else:
            inpaint[-1], goal_exact = goal_inpaint_entry(self.problem, self.state_normalizer, goal, obs, -1)
            exact.append(goal_exact)
        traj = self.sample_states(obs, horizon=h, sampler=sampler, steps=steps, generator=generator,
                                  inpaint=inpaint, guide=guide)
        return self.finish_plan(traj, obs, goal, sampler=sampler, steps=steps, exact=exact, out_device=out_device,
                                **info)
