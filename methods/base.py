"""The contract between planners (`methods/`) and the experiment side (`bench/`).

A task hands a planner a `PlanningProblem`: dimensions, named state slices, and the goal as differentiable torch
functions in *physical* (unnormalised) units. A planner never imports `bench`; `bench` never looks inside a planner.

Shapes: B batch, H horizon, S state (= observation) dim, A action dim, G goal-vector dim, C condition dim.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

# (B, H, S) states, (B, G) goal -> (B,) reward to maximise (higher = closer to the goal)
GoalEnergy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# (B, S) current state, (B, G) goal -> (B, C) condition ("goal difference", e.g. target angle - hinge angle)
GoalCondition = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# (B, G) goal -> (state dims, (B, k) values) to fix in the final planned state (goal inpainting)
GoalInpaint = Callable[[torch.Tensor], tuple[Sequence[int], torch.Tensor]]


@dataclass(frozen=True)
class PlanningProblem:
    """What a task tells a planner. Built by `bench` from a task id; everything is env-agnostic here."""

    task_id: str
    obs_dim: int
    action_dim: int
    goal_dim: int
    cond_dim: int
    # name -> (start, stop) slices of the state vector, and role -> field names
    # (roles used by guidance: "hand", "palm", "contact", "object", "goal_quantity", "fingers").
    fields: Mapping[str, tuple[int, int]]
    roles: Mapping[str, tuple[str, ...]]
    goal_energy: GoalEnergy
    goal_condition: GoalCondition
    goal_inpaint: GoalInpaint
    # Dual-phase guidance: hand-to-contact distance below which the object phase starts (the paper uses 0.1 m);
    # in-hand tasks (pen, block) hold the object from the start and are always in the object phase.
    in_hand: bool = False
    contact_threshold: float = 0.1
    # Per-task guidance scale (the paper picks from {500, 1000, 2000}).
    guidance_scale: float = 1000.0
    # Episode length and control period, for planners that care (receding horizon lives in bench).
    max_episode_steps: int = 200
    extras: Mapping[str, Any] = field(default_factory=dict)

    def dims(self, *names: str) -> list[int]:
        """State indices of the named fields (in order)."""
        out: list[int] = []
        for n in names:
            start, stop = self.fields[n]
            out.extend(range(start, stop))
        return out

    def role_dims(self, role: str) -> list[int]:
        return self.dims(*self.roles.get(role, ()))


@dataclass
class EpisodeBatch:
    """Training data for a planner: whole episodes in physical units, one entry per episode."""

    observations: list[np.ndarray]  # each (T + 1, S)
    actions: list[np.ndarray]  # each (T, A)
    goals: list[np.ndarray]  # each (G,): the goal that episode pursued
    dataset_id: str = ""
    dataset_hash: str = ""

    def __post_init__(self):
        if not (len(self.observations) == len(self.actions) == len(self.goals)):
            raise ValueError("observations, actions and goals must have one entry per episode")
        for i, (o, a) in enumerate(zip(self.observations, self.actions)):
            if len(o) != len(a) + 1:
                raise ValueError(f"episode {i}: {len(o)} observations for {len(a)} actions (need T + 1 and T)")

    def __len__(self) -> int:
        return len(self.observations)


@dataclass
class Plan:
    """A planner's answer for a batch of observations: actions to execute and, where predicted, states."""

    actions: torch.Tensor  # (B, H, A), physical units, actions[:, 0] is executed first
    # (B, H, S): states[:, 0] is the current state as planned, states[:, k] the state predicted after executing
    # actions[:, :k] (Diffuser's [s_k, a_k] layout); None for action-only planners.
    states: torch.Tensor | None = None
    info: dict[str, Any] = field(default_factory=dict)
