"""Shadow Hand block rotate-Z: full (goal yaw ~ U(-pi, pi)) and half-side (train yaw > 0, test yaw < 0).

The env (target_position='ignore', target_rotation='z') draws the goal as a rotation about world z by
yaw ~ U(-pi, pi): desired_goal = (object position, quaternion (cos(yaw/2), 0, 0, sin(yaw/2))). Its `is_success` is
rotation error 2*arccos(clip(w of q_achieved * conj(q_goal))) < 0.1 rad (position ignored). There is no reset
options hook, so the goal is applied by setting `env.unwrapped.goal` after reset and recomputing the observation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium_robotics.utils import rotations

from bench.tasks.base import GoalSpace, HalfSplit, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, ProblemParts, field_slice
from bench.tasks.ghost_layout import GhostMap
from bench.tasks.rules import AnyOfLast, AtFinalStep, Predicate
from data_collection.block.spec import DATASET_ID, ENV_ID, MAX_STEPS, ROT_TOL, rotation_error

ACTION_DIM = 20
DATA_HINT = ("the block expert set is built by the TQC+HER collector (data_collection.block, "
             "`python -m data_collection.block`)")

LAYOUT = StateLayout(
    obs_dim=61,
    obs_key="observation",
    fields=(
        ("robot_qpos", 0, 24),
        ("robot_qvel", 24, 48),
        ("object_qvel", 48, 54),
        ("object_pos", 54, 57),
        ("object_quat", 57, 61),
    ),
    roles=(
        ("hand", ("robot_qpos",)),
        ("contact", ("object_pos",)),
        ("object", ("object_pos", "object_quat", "object_qvel")),
        ("goal_quantity", ("object_quat",)),
    ),
    doc=(
        ("robot_qpos", "24 hand joints (wrist WRJ1/0 + 22 fingers)"),
        ("robot_qvel", "their velocities"),
        ("object_qvel", "block free-joint velocity (linear, angular)"),
        ("object_pos", "block position (= achieved_goal[0:3])"),
        ("object_quat", "block quaternion w,x,y,z (= achieved_goal[3:7])"),
    ),
)


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def quat_yaw(quat) -> float:
    return float(rotations.quat2euler(np.asarray(quat, dtype=np.float64))[..., 2])


@dataclass(frozen=True)
class BlockRotated(Predicate):
    """The env's `is_success`: rotation error between block and goal quaternion < rot_tol (position ignored)."""

    rot_tol: float = ROT_TOL

    def __call__(self, obs, goal, infos=None):
        return rotation_error(np.asarray(obs["achieved_goal"])[..., 3:7], goal["quat"]) < self.rot_tol


@dataclass(frozen=True)
class BlockGoalSpace(GoalSpace):
    description = ("goal yaw ~ U(-pi, pi) about z (as the env draws it); goal = {yaw, quat (w,x,y,z)}; applied by "
                   "setting env.unwrapped.goal[3:7] after reset; goal_vector = quat (= desired_goal[3:7])")

    def sample(self, rng):
        yaw = float(rng.uniform(-math.pi, math.pi))
        return {"yaw": yaw, "quat": yaw_quat(yaw)}

    def vector(self, goal):
        return np.asarray(goal["quat"], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        u = env.unwrapped
        g = np.asarray(u.goal, dtype=np.float64).copy()
        g[3:7] = goal["quat"]
        u.goal = g
        return u._get_obs()

    def rule_observations(self, states):
        states = np.asarray(states)  # achieved_goal is (object_pos, object_quat), both in the flat observation
        pose = slice(LAYOUT.slice("object_pos").start, LAYOUT.slice("object_quat").stop)
        return {"observation": states, "achieved_goal": states[..., pose]}

    def from_episode(self, episode):
        dg = np.asarray(episode.observations["desired_goal"])[0]
        quat = dg[3:7]
        return {"yaw": quat_yaw(quat), "quat": quat}


_EPS = 1e-8


def problem_parts(f) -> ProblemParts:
    """Energy -(1 - |<q, q_goal>|), condition q_goal - q (q sign-aligned: q and -q are one rotation), inpaint
    object quaternion = q_goal; in hand from the start, so the contact distance is 0."""
    import torch

    quat = field_slice(f, "object_quat")

    def _unit(q):
        return q / (q.norm(dim=-1, keepdim=True) + _EPS)

    def energy(states, goal):
        q = _unit(states[..., quat])
        g = _unit(goal[:, None, :4])
        return -(1.0 - (q * g).sum(-1).abs()).mean(dim=1)

    def condition(obs, goal):
        q = obs[:, quat]
        g = goal[:, :4]
        sign = torch.where((q * g).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
        return g - sign * q  # q and -q are the same rotation: difference to the nearer one

    def inpaint(goal):
        return list(range(quat.start, quat.stop)), goal[:, :4]

    def contact_distance(states):
        return torch.zeros(states.shape[:-1], dtype=states.dtype, device=states.device)

    roles = {
        "hand": ("robot_qpos",),
        "contact": ("object_pos",),
        "object": ("object_pos", "object_quat", "object_qvel"),
        "goal_quantity": ("object_quat",),
        "fingers": ("fingers",),
        "wrist": ("wrist",),
    }
    extra = (("wrist", 0, 2), ("fingers", 2, 24))
    return ProblemParts(extra, roles, energy, condition, inpaint, contact_distance, cond_dim=4, in_hand=True)


FAMILY = EnvFamily(
    name="block",
    action_dim=ACTION_DIM,
    problem=problem_parts,
    guidance_scale=500.0,  # in hand (guidance acts on the whole plan) on an O(1) quaternion alignment: the smallest
    cond_dp="diffusion_policy",
    data_hint=DATA_HINT,
    ghost=GhostMap(copies=((0, 0, 24), (54, 24, 7))),
    paper_hz=6.92,
    paper_efficiency_horizons=(8, 8),  # the paper's implementation details plan 8 on the block
    heldout_dataset="dexbench/block-rotate-z/tqc-heldout-v0",  # make data-heldout (tries from 1 000 000)
)

BLOCK_SPLIT = HalfSplit(
    name="block_goal_yaw",
    quantity="goal yaw (of desired_goal quaternion)",
    value=lambda g: float(g["yaw"]),
    train_sign=+1,
    train_side="positive yaw",
    test_side="negative yaw",
)

_COMMON = dict(
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=BlockGoalSpace(),
    rule=AtFinalStep(BlockRotated()),
    alt_rules=(("any_last5", AnyOfLast(BlockRotated(), window=5)),),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
)

BLOCK_FULL = TaskSpec(
    id="block_full",
    description="rotate the block about z to a random goal yaw (is_success at the final step)",
    paper="Table 2, Manipulate Block Rotate-Z; 5000 TQC+HER expert trajectories",
    **_COMMON,
)

BLOCK_HALF = TaskSpec(
    id="block_half",
    description="train on positive goal yaw, test on negative goal yaw (is_success at the final step)",
    split=BLOCK_SPLIT,
    paper="Table 2, Half-side Rotate-Z: 'trained on positive goal yaw angles but tested on negative ones'",
    **_COMMON,
)

TASKS = (BLOCK_FULL, BLOCK_HALF)
