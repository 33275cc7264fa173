"""A toy task module, complete in one file (the example of docs/tasks.md, "Adding a task"): a point that should
reach a fixed position. tests/bench/tasks/test_one_file_task.py registers it without any other edit."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.tasks.base import GoalSpace, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, Horizons, ProblemParts, field_slice
from bench.tasks.rules import HoldAtEnd, Predicate

LAYOUT = StateLayout(
    obs_dim=4,
    fields=(("hand", 0, 2), ("point", 2, 3), ("point_velocity", 3, 4)),
    roles=(("hand", ("hand",)), ("contact", ("point",)), ("object", ("point",)), ("goal_quantity", ("point",))),
    doc=(("hand", "two actuated joints"), ("point", "position of the point, m"), ("point_velocity", "its velocity")),
)


@dataclass(frozen=True)
class PointNear(Predicate):
    """|point - goal x| <= tol."""

    tol: float = 0.05

    def __call__(self, obs, goal, infos=None):
        return np.abs(np.asarray(obs)[..., 2] - goal["x"]) <= self.tol


@dataclass(frozen=True)
class FixedPoint(GoalSpace):
    x: float = 0.5
    description = "a fixed target position x; goal_vector = [x]"

    def sample(self, rng):
        return {"x": float(self.x)}

    def vector(self, goal):
        return np.array([goal["x"]], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        return obs

    def from_episode(self, episode):
        return self.sample(None)


def problem_parts(f) -> ProblemParts:
    """Energy -|point - x|, condition x - point, inpaint point = x; the hand is always at the point."""
    import torch

    point = field_slice(f, "point")

    def energy(states, goal):
        return -(states[..., point][..., 0] - goal[:, None, 0]).abs().mean(dim=1)

    def condition(obs, goal):
        return goal[:, :1] - obs[:, point]

    def inpaint(goal):
        return list(range(point.start, point.stop)), goal[:, :1]

    def contact_distance(states):
        return torch.zeros(states.shape[:-1], dtype=states.dtype, device=states.device)

    roles = {"hand": ("hand",), "contact": ("point",), "object": ("point",), "goal_quantity": ("point",),
             "fingers": ("hand",), "wrist": ()}
    return ProblemParts((), roles, energy, condition, inpaint, contact_distance, cond_dim=1, in_hand=True)


FAMILY = EnvFamily(
    name="toy_reach",
    action_dim=2,
    problem=problem_parts,
    guidance_scale=100.0,
    cond_dp="diffusion_policy",
    horizons=Horizons(16, 4),
    data_hint="the toy set is not built anywhere (a registry test only)",
)

TOY_REACH = TaskSpec(
    id="toy_reach",
    description="move the point to x = 0.5 and hold it there",
    env_id="ToyReach-v0",
    max_episode_steps=50,
    goal_space=FixedPoint(),
    rule=HoldAtEnd(PointNear(), hold_steps=5),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id="dexbench/toy-reach/none-v0",
)

TASKS = (TOY_REACH,)
