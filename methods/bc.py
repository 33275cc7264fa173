"""Behaviour cloning: an MLP from the current observation and goal condition to a chunk of actions.

Not in the paper. It is the harness's example of a planner written from `docs/planners.md`, and a useful row: how
much of a diffusion planner's score does a plain regression onto the expert's actions already get at this budget?

Model: with ``c_t = [normalise(o_t), normalise(goal_condition(o_t, g))]`` and the normalised expert actions
``A_t = (a_t .. a_{t+H-1})`` (padded past the episode's end by repeating its last action, as Diffusion Policy does)::

    A_t ~= f_theta(c_t),   loss E || A_t - f_theta(c_t) ||^2

``f_theta`` is an MLP (``layers`` hidden layers of width ``hidden``, Mish). The runner executes the first
``replan_every`` actions of each plan; ``horizon`` is the chunk the network predicts. Action-only: no states.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from methods.backbone import Normalizer
from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.common import NamedWindows, batch_inputs, fit_policy_normalizers, goal_condition_rows, model_device
from methods.planner import Planner, PlannerConfig

__all__ = ["BCConfig", "BehaviourCloning"]


@dataclass(frozen=True)
class BCConfig(PlannerConfig):
    horizon: int = 8  # actions predicted per call (the action chunk)
    hidden: int = 256
    layers: int = 3

    def __post_init__(self):
        if self.horizon < 1 or self.hidden < 1 or self.layers < 1:
            raise ValueError(f"horizon, hidden and layers must be >= 1 (got {self.horizon}, {self.hidden}, "
                             f"{self.layers})")


class BehaviourCloning(Planner):
    method_id = "bc"
    Config = BCConfig
    predicts_states = False

    def __init__(self, config: BCConfig, problem: PlanningProblem):
        super().__init__(config, problem)
        s_dim, a_dim, c_dim = problem.obs_dim, problem.action_dim, problem.cond_dim
        self.obs_normalizer = Normalizer(s_dim, config.normalizer)
        self.action_normalizer = Normalizer(a_dim, config.normalizer)
        self.cond_normalizer = Normalizer(c_dim, config.normalizer)
        dims = [s_dim + c_dim] + [config.hidden] * config.layers
        blocks = [m for i, o in zip(dims[:-1], dims[1:]) for m in (nn.Linear(i, o), nn.Mish())]
        self.net = nn.Sequential(*blocks, nn.Linear(dims[-1], config.horizon * a_dim))

    # ---- training -------------------------------------------------------------------------------------------
    def fit_normalizers(self, data: EpisodeBatch) -> None:
        fit_policy_normalizers(self, data)

    def _inputs(self, obs: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.obs_normalizer.normalize(obs), self.cond_normalizer.normalize(cond)], dim=-1)

    def training_data(self, data: EpisodeBatch, device="cpu") -> NamedWindows:
        # one row per action (the last repeated once, so a window starts at every action); a window's first row
        # holds its input
        acts, inputs = [], []
        for o, a, g in zip(data.observations, data.actions, data.goals):
            o = torch.as_tensor(np.asarray(o, dtype=np.float32))[:-1]
            a = self.action_normalizer.normalize(torch.as_tensor(np.asarray(a, dtype=np.float32)))
            x = self._inputs(o, goal_condition_rows(self.problem, o, g))
            acts.append(torch.cat([a, a[-1:]]))
            inputs.append(torch.cat([x, x[-1:]]))
        return NamedWindows({"a": acts, "x": inputs}, self.config.horizon, device=device)

    def loss(self, batch):
        target = batch["a"]
        pred = self.net(batch["x"][:, 0]).view_as(target)
        loss = torch.mean((pred - target) ** 2)
        return loss, {"mse": loss.detach()}

    # ---- inference ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, obs, goal, *, history=None, sampler: str = "ddpm", steps: int | None = None,
             generator: torch.Generator | None = None, horizon: int | None = None) -> Plan:
        """Deterministic: ``sampler``, ``steps`` and ``generator`` do not apply. ``horizon`` at most the chunk."""
        out_device = obs.device if isinstance(obs, torch.Tensor) else None
        obs, goal = batch_inputs(obs, goal, self.problem, model_device(self))
        h = self.config.horizon if horizon is None else int(horizon)
        if not 1 <= h <= self.config.horizon:
            raise ValueError(f"bc predicts {self.config.horizon} actions a call; asked for {h}")
        cond = self.problem.goal_condition(obs, goal).to(obs.dtype)
        chunk = self.net(self._inputs(obs, cond)).view(obs.shape[0], self.config.horizon, -1)[:, :h]
        actions = self.action_normalizer.unnormalize(chunk)
        info = {"method_id": self.method_id, "horizon": h, "n_action_steps": h, "n_valid_actions": h}
        return Plan(actions=actions.to(out_device if out_device is not None else obs.device), states=None,
                    info=info)
