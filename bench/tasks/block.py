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
from bench.tasks.rules import AnyOfLast, AtFinalStep, Predicate

ENV_ID = "HandManipulateBlockRotateZ-v1"
MAX_STEPS = 100
DATASET_ID = "dexbench/block-rotate-z/tqc-expert-v0"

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


def rotation_error(q_achieved, q_goal) -> np.ndarray:
    """The env's rotation distance (manipulate.py `_goal_distance`), batched over leading axes."""
    q_achieved = np.asarray(q_achieved, dtype=np.float64)
    q_goal = np.broadcast_to(np.asarray(q_goal, dtype=np.float64), q_achieved.shape)
    diff = rotations.quat_mul(q_achieved, rotations.quat_conjugate(q_goal))
    return 2.0 * np.arccos(np.clip(diff[..., 0], -1.0, 1.0))


@dataclass(frozen=True)
class BlockRotated(Predicate):
    """The env's `is_success`: rotation error between block and goal quaternion < rot_tol (position ignored)."""

    rot_tol: float = 0.1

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
    train_data="block",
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
