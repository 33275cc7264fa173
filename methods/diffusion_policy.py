"""Diffusion Policy (Chi et al., "Diffusion Policy: Visuomotor Policy Learning via Action Diffusion", RSS 2023),
the CNN variant, with the goal condition added, as the DexHandDiff paper's action-diffusion baseline.

Model: the temporal U-Net denoises normalised *action* sequences ``A_t = (a_t .. a_{t+T_p-1})`` conditioned by FiLM
on the global condition ``c_t = [o_{t-T_o+1} .. o_t (normalised, stacked), normalise(goal_condition(o_t, g))]``
with ``T_o = n_obs_steps = 2`` (at an episode's start the first observation is repeated, as DP pads)::

    A_t ~ p_theta(A | c_t),   loss E || A_t^0 - f_theta(A_t^i, i, c_t) ||^2

Settings and where we depart from DP's own defaults (and why):

* ``T_p = horizon = 16`` (DP's prediction horizon) and ``T_a = n_action_steps = 8`` executed actions, exposed as
  ``Plan.info["n_action_steps"]``; the runner decides execution (receding horizon lives in bench). 16 is a
  multiple of 8, so the paper's U-Net (dim_mults (1,2,4,8)) takes it; ``plan_horizon``/``horizon=`` may shorten it.
* Our action window starts at the current step ``t`` (``actions[:, 0]`` is executed first, the ``Plan``
  contract), where DP's starts at ``t - T_o + 1`` and skips the first ``T_o - 1`` predicted actions.
* ``K = 20`` steps with x0 prediction, to match the paper's setting for its classifier-free baselines (DP's own
  default is 100 epsilon-prediction DDPM steps); the shared cosine schedule (DP: ``squaredcos_cap_v2`` too).
* The shared temporal U-Net (dim 32) instead of DP's ConditionalUnet1D (down dims 256/512/1024): same design
  (1-D conv residual blocks, FiLM of the global condition in every block), one backbone for every method.
* No condition dropout by default (``cond_drop_prob = 0``, ``cfg_weight = None``: the plain conditional model, as DP);
  set both for classifier-free guidance.
* The shared training loop (Adam 2e-4, Diffuser's EMA) rather than DP's AdamW 1e-4 with EMA power 0.75.

Action-only: ``predicts_states = False`` and ``Plan.states`` is None.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from methods.backbone import Normalizer, make_loss_weights
from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.common import (
    NamedWindows,
    batch_inputs,
    fit_policy_normalizers,
    goal_condition_rows,
    model_device,
    resolve_horizon,
)
from methods.planner import DiffusionInputs, DiffusionPlanner, DiffusionPlannerConfig

__all__ = ["DiffusionPolicyConfig", "DiffusionPolicy"]


@dataclass(frozen=True)
class DiffusionPolicyConfig(DiffusionPlannerConfig):
    horizon: int = 16  # T_p, DP's prediction horizon (a multiple of 8 for dim_mults (1,2,4,8))
    n_obs_steps: int = 2  # T_o
    n_action_steps: int = 8  # T_a, reported in Plan.info (capped at the plan horizon); the runner executes
    plan_horizon: int | None = None  # sampling horizon (None: horizon); plan(horizon=...) overrides
    cond_drop_prob: float = 0.0  # classifier-free training (off: DP is a plain conditional model)
    cfg_weight: float | None = None  # None: conditional model; w: uncond + w (cond - uncond)

    def __post_init__(self):
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        if self.n_action_steps < 1:  # above the horizon it is capped at plan time (Plan.info reports the cap)
            raise ValueError(f"n_action_steps must be >= 1, got {self.n_action_steps}")
        if not 0.0 <= self.cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {self.cond_drop_prob}")


class DiffusionPolicy(DiffusionPlanner):
    method_id = "diffusion_policy"
    Config = DiffusionPolicyConfig
    predicts_states = False

    def __init__(self, config: DiffusionPolicyConfig, problem: PlanningProblem):
        super().__init__(config, problem)
        s_dim, a_dim, c_dim = problem.obs_dim, problem.action_dim, problem.cond_dim
        self.obs_normalizer = Normalizer(s_dim, config.normalizer)
        self.action_normalizer = Normalizer(a_dim, config.normalizer)
        self.cond_normalizer = Normalizer(c_dim, config.normalizer)
        self.global_cond_dim = config.n_obs_steps * s_dim + c_dim
        self.diffusion = self.build_diffusion(a_dim, make_loss_weights(config.horizon, a_dim),
                                              cond_dim=self.global_cond_dim, cond_drop_prob=config.cond_drop_prob)

    # ---- training -------------------------------------------------------------------------------------------
    def fit_normalizers(self, data: EpisodeBatch) -> None:
        fit_policy_normalizers(self, data)

    def _global_cond_rows(self, obs: np.ndarray, goal: np.ndarray) -> torch.Tensor:
        """``c_t`` for t = 0 .. T-1 of one episode (T actions): stacked normalised history + normalised goal cond."""
        obs = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        t_len = len(obs) - 1
        on = self.obs_normalizer.normalize(obs[:t_len])
        n = self.config.n_obs_steps
        t = torch.arange(t_len)
        hist = [on[(t - k).clamp_min(0)] for k in range(n - 1, -1, -1)]  # oldest first, ending with o_t
        cond = self.cond_normalizer.normalize(goal_condition_rows(self.problem, obs[:t_len], goal))
        return torch.cat([*hist, cond], dim=1)

    def training_data(self, data: EpisodeBatch, device="cpu") -> NamedWindows:
        # one row per action; the last row is repeated once so a window can start at every action (then end
        # padding repeats the last action, as DP's sampler pads after the episode)
        acts, conds = [], []
        for o, a, g in zip(data.observations, data.actions, data.goals):
            a = self.action_normalizer.normalize(torch.as_tensor(np.asarray(a, dtype=np.float32)))
            c = self._global_cond_rows(o, g)
            acts.append(torch.cat([a, a[-1:]]))
            conds.append(torch.cat([c, c[-1:]]))
        return NamedWindows({"a": acts, "global_cond": conds}, self.config.horizon, device=device)

    def diffusion_inputs(self, batch) -> DiffusionInputs:
        return DiffusionInputs(batch["a"], batch["global_cond"][:, 0], None, (), tuple(range(batch["a"].shape[-1])))

    def loss(self, batch):
        d = self.diffusion_inputs(batch)
        return self.diffusion.compute_loss(d.x0, d.cond, d.inpaint, batch=batch)

    # ---- inference ------------------------------------------------------------------------------------------
    def global_condition(self, obs: torch.Tensor, goal: torch.Tensor, history: torch.Tensor | None) -> torch.Tensor:
        """``c_t`` for a batch: ``history`` (B, k, S) holds recent observations oldest first and *ends with the
        current one* (``history[:, -1] == obs``); the last ``n_obs_steps`` are used, fewer are padded by repeating
        the oldest; ``None`` repeats ``obs``."""
        n = self.config.n_obs_steps
        if history is None:
            frames = obs[:, None].expand(-1, n, -1)
        else:
            history = torch.as_tensor(history, dtype=obs.dtype, device=obs.device)
            if history.ndim == 2:
                history = history[:, None]
            if history.ndim != 3 or history.shape[0] != obs.shape[0] or history.shape[2] != obs.shape[1]:
                raise ValueError(f"history must be (B={obs.shape[0]}, k, S={obs.shape[1]}), got {tuple(history.shape)}")
            if not torch.allclose(history[:, -1], obs, atol=1e-5, rtol=1e-5):
                raise ValueError("history[:, -1] must be the current observation (history ends with obs)")
            frames = history[:, -n:]
            if frames.shape[1] < n:
                frames = torch.cat([frames[:, :1].expand(-1, n - frames.shape[1], -1), frames], dim=1)
        frames = self.obs_normalizer.normalize(frames)
        cond = self.cond_normalizer.normalize(self.problem.goal_condition(obs, goal).to(obs.dtype))
        return torch.cat([frames.reshape(obs.shape[0], -1), cond], dim=1)

    @torch.no_grad()
    def plan(self, obs, goal, *, history=None, sampler: str = "ddpm", steps: int | None = None,
             generator: torch.Generator | None = None, horizon: int | None = None,
             cfg_weight: float | None = None) -> Plan:
        """``cfg_weight`` (keyword) overrides the config's for this call."""
        out_device = obs.device if isinstance(obs, torch.Tensor) else None
        obs, goal = batch_inputs(obs, goal, self.problem, model_device(self))
        h = resolve_horizon(horizon, self.config.plan_horizon, self.config.horizon, self.diffusion.model)
        w = self.config.cfg_weight if cfg_weight is None else float(cfg_weight)
        out = self.diffusion.sample(
            obs.shape[0], h, sampler=sampler, num_inference_steps=steps, generator=generator,
            cond=self.global_condition(obs, goal, history), cfg_weight=w, device=obs.device,
        )
        actions = self.action_normalizer.unnormalize(out.trajectory)
        info = {
            "method_id": self.method_id, "sampler": sampler,
            "steps": self.config.n_diffusion_steps if steps is None else int(steps), "horizon": h,
            "n_action_steps": min(self.config.n_action_steps, h), "n_valid_actions": h,
            "n_obs_steps": self.config.n_obs_steps, "cfg_weight": w,
        }
        dev = out_device if out_device is not None else obs.device
        return Plan(actions=actions.to(dev), states=None, info=info)
