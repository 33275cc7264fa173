"""Decision Diffuser (Ajay et al., "Is Conditional Generative Modeling All You Need for Decision-Making?", ICLR
2023), with the goal as its condition, as the DexHandDiff paper's classifier-free baseline.

Model: a temporal U-Net over normalised state trajectories ``tau = (s_0 .. s_{H-1})`` with FiLM conditioning on
``y = normalise(problem.goal_condition(s_0, g))`` -- the "difference between the current object state and the
goal", computed for *every* training window from its first state and its episode's goal. Classifier-free training:
``y`` is replaced by the learned null condition with probability ``cond_drop_prob`` (0.25). Sampling combines the
two (DexHandDiff Eq. 4, on the x0 output since we predict x0 as the paper does for its CFG baselines)::

    f_hat = f_theta(tau^i, null, i) + w (f_theta(tau^i, y, i) - f_theta(tau^i, null, i)),   w = cfg_weight = 1.2

so ``w = 0`` is the unconditional model and ``w = 1`` the conditional one. ``s_0`` is inpainted (training and
sampling); actions come from the inverse dynamics ``a_t = f_phi(s_t, s_{t+1})`` trained in the same loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from methods.backbone import Normalizer
from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.common import (
    StateDiffusionConfig,
    StateDiffusionPlanner,
    batch_inputs,
    fit_normalizer,
    goal_condition_rows,
    model_device,
    resolve_horizon,
)

__all__ = ["DecisionDiffuserConfig", "DecisionDiffuser"]


@dataclass(frozen=True)
class DecisionDiffuserConfig(StateDiffusionConfig):
    cond_drop_prob: float = 0.25  # DD's condition dropout
    cfg_weight: float = 1.2  # DD's guidance weight w at test time

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {self.cond_drop_prob}")


class DecisionDiffuser(StateDiffusionPlanner):
    method_id = "decision_diffuser"
    Config = DecisionDiffuserConfig

    def __init__(self, config: DecisionDiffuserConfig, problem: PlanningProblem):
        super().__init__(config, problem, cond_dim=problem.cond_dim, cond_drop_prob=config.cond_drop_prob)
        self.cond_normalizer = Normalizer(problem.cond_dim, config.normalizer)

    # ---- training -------------------------------------------------------------------------------------------
    def _episode_conditions(self, data: EpisodeBatch) -> list[torch.Tensor]:
        return [goal_condition_rows(self.problem, o, g) for o, g in zip(data.observations, data.goals)]

    def fit_normalizers(self, data: EpisodeBatch) -> None:
        super().fit_normalizers(data)
        # the condition of every state a window can start at (all but the final one, which has no action)
        conds = [c[:-1] if len(c) > 1 else c for c in self._episode_conditions(data)]
        self.cond_normalizer.load_state_dict(fit_normalizer(conds, self.config.normalizer).state_dict())

    def extra_columns(self, data: EpisodeBatch) -> dict[str, list]:
        return {"cond": [self.cond_normalizer.normalize(c) for c in self._episode_conditions(data)]}

    def train_condition(self, batch):
        return batch["cond"][:, 0]  # y of the window's first state s_0

    # ---- inference ------------------------------------------------------------------------------------------
    def condition(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Normalised ``y = goal_condition(s, g)`` for a batch of current states (B, C)."""
        return self.cond_normalizer.normalize(self.problem.goal_condition(obs, goal).to(obs.dtype))

    def plan(self, obs, goal, *, history=None, sampler: str = "ddpm", steps: int | None = None,
             generator: torch.Generator | None = None, horizon: int | None = None,
             cfg_weight: float | None = None) -> Plan:
        """``cfg_weight`` (keyword) overrides the config's w for this call (0: unconditional, 1: conditional)."""
        out_device = obs.device if isinstance(obs, torch.Tensor) else None
        obs, goal = batch_inputs(obs, goal, self.problem, model_device(self))
        h = resolve_horizon(horizon, self.config.plan_horizon, self.config.horizon, self.diffusion.model)
        w = float(self.config.cfg_weight if cfg_weight is None else cfg_weight)
        traj = self.sample_states(
            obs, horizon=h, sampler=sampler, steps=steps, generator=generator,
            inpaint=self.current_state_inpaint(obs), cond=self.condition(obs, goal), cfg_weight=w,
        )
        return self.finish_plan(traj, obs, goal, sampler=sampler, steps=steps, out_device=out_device, cfg_weight=w)
