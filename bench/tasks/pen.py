"""Pen re-orientation: full (the env's target distribution) and half-side (train right, test left).

The env draws the target as Euler (roll, pitch, 0) with roll, pitch ~ U(-1, 1); the target axis is the z column of
that rotation, whose world-x component is sin(pitch) (measured: x in [-0.841, 0.841], z in [0.31, 1]). The pen
starts lying horizontally along +x (obs[33:36] = [1, 0, 0] at reset). So the x component of the target axis is
the cosine of the rotation the pen needs: x > 0 ("right", the side the pen already points to) needs 33-90 deg,
x < 0 ("left") needs 90-147 deg, the paper's "nearly 180-degree arc".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium_robotics.utils import rotations

from bench.tasks.base import GoalSpace, HalfSplit, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, ProblemParts, field_slice
from bench.tasks.ghost_layout import Fit, GhostMap, body_id, site_position
from bench.tasks.rules import CountSteps, Predicate, episode_step_observations
from data_collection.adroit_specs import PEN as PEN_DATA

ENV_ID = "AdroitHandPen-v1"
MAX_STEPS = 100  # D4RL and Minari cut pen episodes at 100 steps
DATASET_ID = "D4RL/pen/expert-v2"

LAYOUT = StateLayout(
    obs_dim=45,
    fields=(
        ("hand_joints", 0, 24),
        ("pen_pos", 24, 27),
        ("pen_qvel", 27, 33),
        ("pen_linvel", 27, 30),
        ("pen_angvel", 30, 33),
        ("pen_axis", 33, 36),
        ("target_axis", 36, 39),
        ("pen_minus_target_pos", 39, 42),
        ("pen_minus_target_axis", 42, 45),
    ),
    roles=(
        ("hand", ("hand_joints",)),
        ("contact", ("pen_pos",)),
        ("object", ("pen_pos", "pen_axis", "pen_qvel")),
        ("goal_quantity", ("pen_axis",)),
        ("goal", ("target_axis",)),
    ),
    doc=(
        ("hand_joints", "wrist WRJ1/0 and 22 finger joints (the hand is fixed, no arm)"),
        ("pen_pos", "pen body position"),
        ("pen_qvel", "pen joint velocities (3 slides, 3 hinges)"),
        ("pen_axis", "pen axis unit vector (top - bottom)"),
        ("target_axis", "target axis unit vector"),
        ("pen_minus_target_pos", "pen position - target position (site eps_ball)"),
        ("pen_minus_target_axis", "pen axis - target axis"),
    ),
)


def target_axis(quat: np.ndarray) -> np.ndarray:
    """Target axis (world) of a target body quaternion (w, x, y, z): the env's tar_top - tar_bottom direction."""
    return rotations.quat2mat(np.asarray(quat, dtype=np.float64))[..., :, 2]


@dataclass(frozen=True)
class PenAligned(Predicate):
    """The env's per-step success: |pen - target position| < dist_tol and cos(pen axis, target axis) > cos_min."""

    dist_tol: float = 0.075
    cos_min: float = 0.95

    def __call__(self, obs, goal, infos=None):
        obs = np.asarray(obs)
        dist = np.linalg.norm(obs[..., 39:42], axis=-1)
        cos = np.sum(obs[..., 33:36] * obs[..., 36:39], axis=-1)
        return (dist < self.dist_tol) & (cos > self.cos_min)


@dataclass(frozen=True)
class PenGoalSpace(GoalSpace):
    description = ("target orientation: Euler (U(-1,1), U(-1,1), 0) as the env draws it; goal = {euler, quat "
                   "(w,x,y,z), axis}; applied via desired_orien; goal_vector = target axis (= obs[36:39])")

    def sample(self, rng):
        euler = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), 0.0])
        quat = rotations.euler2quat(euler)
        return {"euler": euler, "quat": quat, "axis": target_axis(quat)}

    def vector(self, goal):
        return np.asarray(goal["axis"], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        u = env.unwrapped
        st = u.get_env_state()
        st = {k: np.asarray(st[k], dtype=np.float64).copy() for k in ("qpos", "qvel", "desired_orien")}
        st["desired_orien"] = np.asarray(goal["quat"], dtype=np.float64).copy()
        u.set_env_state(st)
        return u._get_obs()

    def relabel(self, observations, old_vector, new_vector):
        obs = np.array(observations, copy=True)
        axis = np.asarray(new_vector, dtype=obs.dtype)
        obs[..., 36:39] = axis
        obs[..., 42:45] = obs[..., 33:36] - axis  # the target position (39:42) does not depend on the goal
        return obs

    def from_episode(self, episode):
        obs = episode_step_observations(episode)
        goal = {"axis": np.asarray(obs[0, 36:39], dtype=np.float64)}
        state = (getattr(episode, "infos", None) or {}).get("state")
        if state is not None and "desired_orien" in state:
            quat = np.asarray(state["desired_orien"])[0]
            goal["quat"] = quat
            goal["axis"] = target_axis(quat)
        return goal


PEN_LENGTH = 1.0  # adroit_pen.py divides top - bottom by pen_length = 1.0
_EPS = 1e-8


def problem_parts(f) -> ProblemParts:
    """Energy cos(pen axis, target axis), condition target - pen axis, inpaint pen axis = target and
    pen - target axis = 0; in hand from the start, so the contact distance is 0 (always the object phase)."""
    import torch

    axis, diff = field_slice(f, "pen_axis"), field_slice(f, "pen_minus_target_axis")

    def energy(states, goal):
        a = states[..., axis]
        g = goal[:, None, :3]
        cos = (a * g).sum(-1) / (a.norm(dim=-1) * g.norm(dim=-1) + _EPS)
        return cos.mean(dim=1)

    def condition(obs, goal):
        return goal[:, :3] - obs[:, axis]

    def inpaint(goal):
        dims = list(range(axis.start, axis.stop)) + list(range(diff.start, diff.stop))
        return dims, torch.cat([goal[:, :3], torch.zeros_like(goal[:, :3])], dim=1)

    def contact_distance(states):
        return torch.zeros(states.shape[:-1], dtype=states.dtype, device=states.device)

    roles = {
        "hand": ("hand_joints",),
        "contact": ("pen_pos",),
        "object": ("pen_pos", "pen_axis", "pen_qvel"),
        "goal_quantity": ("pen_axis",),
        "goal": ("target_axis",),
        "fingers": ("fingers",),
        "wrist": ("wrist",),
    }
    extra = (("wrist", 0, 2), ("fingers", 2, 24))
    return ProblemParts(extra, roles, energy, condition, inpaint, contact_distance, cond_dim=3, in_hand=True)


def _pen_pose(model, data, obs):
    axis = (site_position(model, data, "object_top") - site_position(model, data, "object_bottom")) / PEN_LENGTH
    return np.concatenate([data.xpos[body_id(model, "Object")] - obs[24:27], axis - obs[33:36]])


FAMILY = EnvFamily(
    name="pen",
    action_dim=PEN_DATA.action_dim,
    problem=problem_parts,
    guidance_scale=500.0,  # in hand (guidance acts on the whole plan) on an O(1) cosine: the smallest scale
    cond_dp="diffusion_policy",
    adroit=PEN_DATA,
    ghost=GhostMap(copies=((0, 0, 24),), fits=(Fit(tuple(range(24, 30)), (24, 25, 26, 33, 34, 35), _pen_pose),),
                   derived=tuple(range(36, 45))),
    paper_hz=5.88,
    heldout_dataset="dexbench/pen/dapg-heldout-v0",  # make data-heldout (seeds from 1 000 000)
)

# "right" = target axis pointing to +x, the side the pen starts pointing to.
PEN_SPLIT = HalfSplit(
    name="pen_target_axis_x",
    quantity="target axis x component (obs[36]; pen starts along +x)",
    value=lambda g: float(np.asarray(g["axis"])[0]),
    train_sign=+1,
    train_side="right hemisphere",
    test_side="left hemisphere",
)

_COMMON = dict(
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=PenGoalSpace(),
    rule=CountSteps(PenAligned(), min_steps=20),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
)

PEN_FULL = TaskSpec(
    id="pen_full",
    description="re-orient the pen to a random target (D4RL rule: aligned on more than 20 of 100 steps)",
    paper="Table 2, Pen Full Re-orientation",
    **_COMMON,
)

PEN_HALF = TaskSpec(
    id="pen_half",
    description="train on right-hemisphere targets (axis x > 0), test on left ones (x < 0, ~90-147 deg turn)",
    split=PEN_SPLIT,
    paper="Table 2, Pen Half-side Re-orientation: train right-hemisphere, test left-hemisphere orientations",
    **_COMMON,
)

TASKS = (PEN_FULL, PEN_HALF)
