"""Relocate: move the ball to a target in the air; full (env distribution) and half-side (train right, test left).

Frame: the arm's base (body `forearm`) is at world (0, -0.7, 0.2) and reaches along +y over the table, z up, so
from the robot's point of view world +x is its right. "Right half" = target x > 0 (named RIGHT_SIGN = +1).
(The arm slide ARTx moves the hand along world -x: its axis is the forearm's local x, which points to world -x.)
The target is not in the observation (only palm - target and ball - target are): recorded episodes must carry
infos['state']['target_pos'].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.tasks.base import GoalSpace, HalfSplit, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, ProblemParts, field_slice, smooth_norm
from bench.tasks.ghost_layout import Fit, GhostMap, body_id, site_position
from bench.tasks.rules import CountSteps, Predicate, episode_state
from data_collection.adroit_specs import RELOCATE as RELOCATE_DATA

ENV_ID = "AdroitHandRelocate-v1"
MAX_STEPS = 200
DATASET_ID = "D4RL/relocate/expert-v2"

TARGET_LOW = np.array([-0.2, -0.2, 0.15])
TARGET_HIGH = np.array([0.2, 0.2, 0.35])
RIGHT_SIGN = +1  # right half of the table = sign(target x) == RIGHT_SIGN, world frame (robot's right)

LAYOUT = StateLayout(
    obs_dim=39,
    fields=(
        ("hand_joints", 0, 30),
        ("arm_slides", 0, 3),
        ("arm_rot", 3, 6),
        ("wrist", 6, 8),
        ("fingers", 8, 30),
        ("palm_minus_ball", 30, 33),
        ("palm_minus_target", 33, 36),
        ("ball_minus_target", 36, 39),
    ),
    roles=(
        ("hand", ("hand_joints",)),
        ("contact", ("palm_minus_ball",)),
        ("object", ("ball_minus_target",)),
        ("goal_quantity", ("ball_minus_target",)),
    ),
    doc=(
        ("hand_joints", "arm slides ARTx/y/z, rotations ARRx/y/z, wrist WRJ1/0, 22 finger joints"),
        ("palm_minus_ball", "palm (S_grasp) - ball position"),
        ("palm_minus_target", "palm - target position"),
        ("ball_minus_target", "ball - target position (absolute positions are not observed)"),
    ),
)


@dataclass(frozen=True)
class BallAtTarget(Predicate):
    """The env's per-step success: |ball - target| < dist_tol."""

    dist_tol: float = 0.1

    def __call__(self, obs, goal, infos=None):
        return np.linalg.norm(np.asarray(obs)[..., 36:39], axis=-1) < self.dist_tol


@dataclass(frozen=True)
class RelocateGoalSpace(GoalSpace):
    description = ("target xyz: x, y ~ U(-0.2, 0.2), z ~ U(0.15, 0.35) as the env draws it; applied via "
                   "target_pos; goal = {target_pos}; goal_vector = target_pos")

    def sample(self, rng):
        return {"target_pos": rng.uniform(TARGET_LOW, TARGET_HIGH)}

    def vector(self, goal):
        return np.asarray(goal["target_pos"], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        u = env.unwrapped
        st = u.get_env_state()
        st = {k: np.asarray(st[k], dtype=np.float64).copy() for k in ("qpos", "qvel", "obj_pos", "target_pos")}
        st["target_pos"] = np.asarray(goal["target_pos"], dtype=np.float64).copy()
        u.set_env_state(st)  # right after reset, so obj_pos round-trips
        return u._get_obs()

    def relabel(self, observations, old_vector, new_vector):
        obs = np.array(observations, copy=True)
        shift = (np.asarray(old_vector, dtype=np.float64) - np.asarray(new_vector, dtype=np.float64)).astype(obs.dtype)
        obs[..., 33:36] += shift  # palm - target
        obs[..., 36:39] += shift  # ball - target
        return obs

    def from_episode(self, episode):
        try:
            state = episode_state(episode)
        except KeyError as e:
            raise KeyError(f"relocate: the target is not in the observation; {e.args[0]}") from None
        if "target_pos" not in state:
            raise KeyError("relocate: the target is not in the observation and infos['state'] has no "
                           "'target_pos'; re-collect with state infos")
        return {"target_pos": np.asarray(state["target_pos"], dtype=np.float64)[0]}


def problem_parts(f) -> ProblemParts:
    """The target is in the observation (ball - target), so the goal vector is not needed at planning time:
    energy -|ball - target|, condition -(ball - target), inpaint ball - target = 0; contact distance |palm - ball|."""
    import torch

    pb, bt = field_slice(f, "palm_minus_ball"), field_slice(f, "ball_minus_target")

    def energy(states, goal):
        return -states[..., bt].norm(dim=-1).mean(dim=1)

    def condition(obs, goal):  # target - ball
        return -obs[:, bt]

    def inpaint(goal):
        return list(range(bt.start, bt.stop)), torch.zeros(goal.shape[0], 3, dtype=goal.dtype, device=goal.device)

    def contact_distance(states):
        return smooth_norm(states[..., pb])

    roles = {
        "hand": ("hand_joints",),
        # absolute palm and ball positions are not observed: "palm" is empty and the contact point is the
        # palm - ball vector itself (its norm is the hand-to-contact distance, extras["contact_distance"])
        "palm": (),
        "contact": ("palm_minus_ball",),
        "contact_offset": ("palm_minus_ball",),
        "object": ("ball_minus_target",),
        "goal_quantity": ("ball_minus_target",),
        "fingers": ("fingers",),
        "wrist": ("wrist",),
    }
    return ProblemParts((), roles, energy, condition, inpaint, contact_distance, cond_dim=3)


def _relocate_ball(model, data, obs):
    palm, ball = site_position(model, data, "S_grasp"), data.xpos[body_id(model, "Object")]
    target = site_position(model, data, "target")
    return np.concatenate([palm - ball - obs[30:33], ball - target - obs[36:39]])


FAMILY = EnvFamily(
    name="relocate",
    action_dim=RELOCATE_DATA.action_dim,
    problem=problem_parts,
    guidance_scale=2000.0,  # the ball moves ~0.3 m: a small physical range gets the largest scale
    cond_dp="decision_diffuser",
    adroit=RELOCATE_DATA,
    ghost=GhostMap(copies=((0, 0, 30),), fits=(Fit((30, 31, 32), (30, 31, 32, 36, 37, 38), _relocate_ball),),
                   derived=(33, 34, 35)),
    paper_hz=5.78,
    heldout_dataset="dexbench/relocate/dapg-heldout-v0",  # make data-heldout (seeds from 1 000 000)
)

RELOCATE_SPLIT = HalfSplit(
    name="relocate_target_x",
    quantity="target x, world frame (robot's right is +x)",
    value=lambda g: float(np.asarray(g["target_pos"])[0]),
    train_sign=RIGHT_SIGN,
    train_side="right half of the table (x > 0)",
    test_side="left half (x < 0)",
)

_COMMON = dict(
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=RelocateGoalSpace(),
    rule=CountSteps(BallAtTarget(), min_steps=25),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
)

RELOCATE_FULL = TaskSpec(
    id="relocate_full",
    description="move the ball to a random target (D4RL rule: within 0.1 on more than 25 of 200 steps)",
    paper="Table 2, Relocate Full Relocation",
    **_COMMON,
)

RELOCATE_HALF = TaskSpec(
    id="relocate_half",
    description="train on right-half targets (x > 0, robot's right), test on left-half targets (x < 0)",
    split=RELOCATE_SPLIT,
    paper="Table 2, Half-side Relocation: 'target right-half table training but left-half testing'",
    **_COMMON,
)

TASKS = (RELOCATE_FULL, RELOCATE_HALF)
