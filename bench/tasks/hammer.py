"""Hammer: drive the nail fully (D4RL rule) or to half depth and retract (trained on the full-drive data).

Nail geometry (adroit_hammer.xml): the nail is a slide joint `nail_dir` (range [-0.01, 0.09]) along the board's -z;
its head site S_target sits 0.101 above the nail origin, the goal site 0.01 above the board, so the env's success
(head within 0.01 of the goal) is |0.091 - insertion| < 0.01, i.e. insertion > 0.081.
Measured: insertion obs[26] is 0.0 at reset (undriven); the DAPG expert ends every episode at 0.0816 (20/20 seeds,
identical: the drive stops just past the success threshold). So the driven range is 0 -> 0.0816 and half depth is
0.04. During expert strikes the hammer head (site `tool`) comes within 0.018-0.033 of the nail head and the nail's
touch sensor fires at head-nail distances up to 0.054; at rest after driving the head stays 0.054-0.142 away.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium_robotics.utils import rotations

from bench.tasks.base import GoalSpace, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, ProblemParts, field_slice, smooth_norm
from bench.tasks.ghost_layout import Fit, GhostMap, body_id
from bench.tasks.rules import AllOf, AtFinalStep, CountSteps, Never, Predicate
from data_collection.adroit_specs import HAMMER as HAMMER_DATA

ENV_ID = "AdroitHandHammer-v1"
MAX_STEPS = 200
DATASET_ID = "D4RL/hammer/expert-v2"

OBS_NAIL = 26
NAIL_GOAL_OFFSET = 0.091  # insertion at which the nail head sits exactly on the goal site
FULL_DRIVE_DEPTH = 0.0816  # measured final insertion of the DAPG expert
HALF_DRIVE_DEPTH = 0.04  # half of the measured 0 -> 0.0816 range (rounded)
TOOL_OFFSET = np.array([-0.2, 0.0, -0.04])  # site `tool` (hammer head) in the hammer body frame

LAYOUT = StateLayout(
    obs_dim=46,
    fields=(
        ("hand_joints", 0, 26),
        ("arm_rot", 0, 2),
        ("wrist", 2, 4),
        ("fingers", 4, 26),
        ("nail_insertion", 26, 27),
        ("hammer_qvel", 27, 33),
        ("palm", 33, 36),
        ("hammer_pos", 36, 39),
        ("hammer_euler", 39, 42),
        ("nail_head", 42, 45),
        ("nail_touch", 45, 46),
    ),
    roles=(
        ("hand", ("hand_joints", "palm")),
        ("contact", ("hammer_pos",)),
        ("object", ("hammer_pos", "hammer_euler", "hammer_qvel", "nail_insertion")),
        ("goal_quantity", ("nail_insertion",)),
    ),
    doc=(
        ("hand_joints", "arm ARRx, ARRy, wrist WRJ1/0, 22 finger joints"),
        ("nail_insertion", "nail slide qpos (0 undriven, 0.0816 expert full drive, joint range [-0.01, 0.09])"),
        ("hammer_qvel", "hammer joint velocities clipped to [-1, 1]"),
        ("palm", "palm position, site S_grasp"),
        ("hammer_pos", "hammer body position (handle; the grasp point)"),
        ("hammer_euler", "hammer orientation, Euler angles"),
        ("nail_head", "nail head position, site S_target"),
        ("nail_touch", "nail touch sensor, clipped to [-1, 1]"),
    ),
)


def hammer_head_position(obs) -> np.ndarray:
    """Position of the hammer head (site `tool`) from the observation: hammer pos + R(euler) @ TOOL_OFFSET."""
    obs = np.asarray(obs)
    return obs[..., 36:39] + rotations.euler2mat(obs[..., 39:42]) @ TOOL_OFFSET


@dataclass(frozen=True)
class NailAtGoal(Predicate):
    """The env's per-step success: nail head within goal_tol of the goal site (|0.091 - insertion| < goal_tol)."""

    goal_tol: float = 0.01

    def __call__(self, obs, goal, infos=None):
        return np.abs(NAIL_GOAL_OFFSET - np.asarray(obs)[..., OBS_NAIL]) < self.goal_tol


@dataclass(frozen=True)
class NailDepthWithin(Predicate):
    """|insertion - goal target_depth| <= depth_tol."""

    depth_tol: float = 0.01

    def __call__(self, obs, goal, infos=None):
        return np.abs(np.asarray(obs)[..., OBS_NAIL] - goal["target_depth"]) <= self.depth_tol


@dataclass(frozen=True)
class NailBeyond(Predicate):
    """insertion > goal target_depth + depth_tol (overshoot)."""

    depth_tol: float = 0.01

    def __call__(self, obs, goal, infos=None):
        return np.asarray(obs)[..., OBS_NAIL] > goal["target_depth"] + self.depth_tol


@dataclass(frozen=True)
class HammerRetracted(Predicate):
    """Hammer head at least retract_dist from the nail head (and, if require_no_touch, nail sensor silent).

    retract_dist = 0 disables the check.
    """

    retract_dist: float = 0.06
    require_no_touch: bool = True

    def __call__(self, obs, goal, infos=None):
        obs = np.asarray(obs)
        if self.retract_dist <= 0:
            return np.ones(obs.shape[:-1], dtype=bool)
        d = np.linalg.norm(hammer_head_position(obs) - obs[..., 42:45], axis=-1)
        ok = d >= self.retract_dist
        if self.require_no_touch:
            ok = ok & (obs[..., 45] <= 0.0)
        return ok


def half_drive_rule(depth_tol: float = 0.01, retract_dist: float = 0.06) -> AllOf:
    return AllOf((
        AtFinalStep(NailDepthWithin(depth_tol)),
        Never(NailBeyond(depth_tol)),
        AtFinalStep(HammerRetracted(retract_dist)),
    ))


@dataclass(frozen=True)
class HammerGoalSpace(GoalSpace):
    """A fixed nail insertion target; the seed moves the nail board (z ~ U(0.1, 0.25))."""

    target_depth: float

    @property
    def description(self) -> str:  # type: ignore[override]
        return (f"nail insertion target_depth={self.target_depth:g} (fixed; the env's seed draws the board height); "
                "goal_vector = [target_depth]")

    def sample(self, rng):
        return {"target_depth": float(self.target_depth)}

    def vector(self, goal):
        return np.array([goal["target_depth"]], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        return obs  # nothing to set: the depth is a scoring target only

    def from_episode(self, episode):
        return self.sample(None)


def problem_parts(f) -> ProblemParts:
    """Energy -|insertion - depth|, condition depth - insertion, inpaint insertion = depth; contact distance
    |palm - hammer handle|."""
    nail = field_slice(f, "nail_insertion")
    palm, handle = field_slice(f, "palm"), field_slice(f, "hammer_pos")

    def energy(states, goal):
        return -(states[..., nail][..., 0] - goal[:, None, 0]).abs().mean(dim=1)

    def condition(obs, goal):
        return goal[:, :1] - obs[:, nail]

    def inpaint(goal):
        return list(range(nail.start, nail.stop)), goal[:, :1]

    def contact_distance(states):
        return smooth_norm(states[..., palm] - states[..., handle])

    roles = {
        "hand": ("hand_joints", "palm"),
        "palm": ("palm",),
        "contact": ("hammer_pos",),  # the handle: the hammer body origin is the grasp point
        "object": ("hammer_pos", "hammer_euler", "hammer_qvel", "nail_insertion"),
        "goal_quantity": ("nail_insertion",),
        "fingers": ("fingers",),
        "wrist": ("wrist",),
        "nail": ("nail_head", "nail_touch"),
    }
    return ProblemParts((), roles, energy, condition, inpaint, contact_distance, cond_dim=1)


def _hammer_pose(model, data, obs):
    b = body_id(model, "Object")
    return np.concatenate([data.xpos[b] - obs[36:39], data.xmat[b] - rotations.euler2mat(obs[39:42]).ravel()])


FAMILY = EnvFamily(
    name="hammer",
    action_dim=HAMMER_DATA.action_dim,
    problem=problem_parts,
    guidance_scale=2000.0,  # the nail moves 0.08 m: a small physical range gets the largest scale
    cond_dp="decision_diffuser",
    adroit=HAMMER_DATA,
    data_task="hammer_full",  # hammer data carries no goal: every episode is labelled with the full-drive depth
    ghost=GhostMap(copies=((0, 0, 27),), fits=(Fit(tuple(range(27, 33)), tuple(range(36, 42)), _hammer_pose),),
                   derived=(33, 34, 35, 42, 43, 44)),
    paper_hz=5.86,
    heldout_dataset="dexbench/hammer/dapg-heldout-v0",  # make data-heldout (seeds from 1 000 000)
)

HAMMER_FULL = TaskSpec(
    id="hammer_full",
    description="drive the nail fully (D4RL rule: head within 0.01 of the goal on more than 25 of 200 steps)",
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=HammerGoalSpace(FULL_DRIVE_DEPTH),
    rule=CountSteps(NailAtGoal(), min_steps=25),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
    paper="Table 2, Hammer Nail Full Drive",
)

HAMMER_HALF = TaskSpec(
    id="hammer_half",
    description="drive the nail to half depth (0.04), never beyond 0.05, and retract the hammer",
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=HammerGoalSpace(HALF_DRIVE_DEPTH),
    rule=half_drive_rule(),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
    paper="Table 2, Hammer Nail Half Drive: 'drive a nail and stop halfway before retracting'; trained on "
          "full-drive data",
)

TASKS = (HAMMER_FULL, HAMMER_HALF)
