"""Door tasks: open to any angle (the paper's 30/50/70/90/110 degrees) and close. All train on door open-90 data.

Measurements behind the numbers below (gymnasium-robotics 1.4.2, mujoco 3.3.7; see docs/tasks.md):
- DAPG expert on AdroitHandDoor-v1, 100 seeds: the door reaches ~1.57 rad (the hinge limit) by step ~60, the hand
  lets go of the handle at ~1.2-1.4 rad and the door then sags back: over the last 10 steps the hinge is never
  below 1.421 rad (5th percentile 1.457, median 1.511). With angle_tol = 0.1 rad only 88/100 expert episodes
  count as "at 90 degrees"; with 10 degrees (0.1745 rad) all 100 do (margin 0.025 rad).
- Closing from an open door with the handle released jams at 0.309-0.312 rad (17.9 deg; closing torques 20-200 N m
  from start angles 0.6-1.57 rad): the latch bolt hits the frame. With the latch held at 1.5 rad the door shuts to 0.0094.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from bench.tasks.base import GoalSpace, ModelEdit, StateLayout, TaskSpec
from bench.tasks.family import EnvFamily, ProblemParts, field_slice, smooth_norm
from bench.tasks.ghost_layout import Fit, GhostMap, site_position
from bench.tasks.rules import CountSteps, HoldAtEnd, InfoFlag, Predicate
from data_collection.adroit_specs import DOOR as DOOR_DATA

ENV_ID = "AdroitHandDoor-v1"
MAX_STEPS = 200
DATASET_ID = "D4RL/door/expert-v2"
HELDOUT_DATASET_ID = "dexbench/door/dapg-heldout-v0"  # make data-heldout (data_collection.adroit --seed 1000000)

# Observation / qpos indices (FACTS.md section 2, checked in tests against the simulator).
OBS_LATCH, OBS_HINGE = 27, 28
QPOS_HINGE, QPOS_LATCH = 28, 29

STANDARD_HINGE_LIMIT = 1.57  # door_hinge range in the XML: [0, 1.57]
WIDE_HINGE_LIMIT = 2.6  # ~149 deg: the door swings freely up to about there once the range is widened
D4RL_SUCCESS_HINGE = 1.35  # the env's info['success'] threshold
JAM_ANGLE = 0.312  # measured: where closing stops when the handle is not turned

PAPER_ANGLES = (30, 50, 70, 90, 110)

# Door geometry (DAPG's door XML, checked against the simulator in tests): the hinge turns the door leaf about the
# world z axis through its anchor; the latch turns the handle about the leaf's y axis. In the leaf's frame at
# hinge 0, the latch axis sits at LATCH_FROM_HINGE from the hinge anchor and the handle site at HANDLE_FROM_LATCH
# from the latch anchor (latch 0). The frame's position is randomised per episode; the observation fixes it.
LATCH_FROM_HINGE = (-0.46, 0.0, -0.025)
HANDLE_FROM_LATCH = (0.15, -0.15, 0.0)
OPEN_FLAG_AT = 1.0  # rad: the env's open flag is +1 above this hinge angle

LAYOUT = StateLayout(
    obs_dim=39,
    fields=(
        ("hand_joints", 0, 27),
        ("arm_rot", 0, 3),
        ("wrist", 3, 5),
        ("fingers", 5, 27),
        ("latch", 27, 28),
        ("hinge", 28, 29),
        ("palm", 29, 32),
        ("handle", 32, 35),
        ("palm_minus_handle", 35, 38),
        ("open_flag", 38, 39),
    ),
    roles=(
        ("hand", ("hand_joints", "palm")),
        ("contact", ("handle",)),
        ("contact_offset", ("palm_minus_handle",)),
        ("object", ("latch", "hinge")),
        ("goal_quantity", ("hinge",)),
    ),
    doc=(
        ("hand_joints", "arm rotations ARRx/y/z, wrist WRJ1/0, 22 finger joints (the forward slide ARTz is not observed)"),
        ("arm_rot", "ARRx, ARRy, ARRz"),
        ("wrist", "WRJ1, WRJ0"),
        ("fingers", "22 finger joints"),
        ("latch", "latch (handle) angle, rad; qpos[29]"),
        ("hinge", "door hinge angle, rad; qpos[28]"),
        ("palm", "palm position, site S_grasp"),
        ("handle", "handle position, site S_handle"),
        ("palm_minus_handle", "palm - handle"),
        ("open_flag", "+1 if hinge > 1.0 rad else -1 (hard-coded in the env)"),
    ),
)


FIELDS = {n: slice(a, b) for n, a, b in LAYOUT.fields}


def _rot_z(t):
    import torch

    c, s, z, o = torch.cos(t), torch.sin(t), torch.zeros_like(t), torch.ones_like(t)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def _rot_y(t):
    import torch

    c, s, z, o = torch.cos(t), torch.sin(t), torch.zeros_like(t), torch.ones_like(t)
    return torch.stack([torch.stack([c, z, s], -1), torch.stack([z, o, z], -1), torch.stack([-s, z, c], -1)], -2)


def _handle_offset(hinge, latch):
    """Handle site minus hinge anchor (..., 3), world frame, for hinge and latch angles (...)."""
    import torch

    lf = torch.as_tensor(LATCH_FROM_HINGE, dtype=hinge.dtype, device=hinge.device)
    hl = torch.as_tensor(HANDLE_FROM_LATCH, dtype=hinge.dtype, device=hinge.device)
    leaf = lf + (_rot_y(latch) @ hl[:, None])[..., 0]
    return (_rot_z(hinge) @ leaf[..., None])[..., 0]


def angle_encodings(states, ref):
    """`states` (B, H, S) or (B, S) with the handle position, palm - handle and the open flag re-derived from each
    state's hinge and latch angles and the door frame of `ref` (B, S), an observation of the same episode (the
    frame does not move within one). Differentiable in the hinge and latch (the flag is a step)."""
    import torch

    hinge_sl, latch_sl = FIELDS["hinge"], FIELDS["latch"]
    h_sl, p_sl, f_sl = FIELDS["handle"], FIELDS["palm"], FIELDS["open_flag"]
    anchor = ref[:, h_sl] - _handle_offset(ref[:, hinge_sl.start], ref[:, latch_sl.start])
    if states.ndim == 3:
        anchor = anchor[:, None]
    handle = anchor + _handle_offset(states[..., hinge_sl.start], states[..., latch_sl.start])
    flag = torch.where(states[..., hinge_sl] > OPEN_FLAG_AT, 1.0, -1.0).to(states.dtype)
    return torch.cat([states[..., :h_sl.start], handle, states[..., p_sl] - handle, flag,
                      states[..., f_sl.stop:]], -1)


# ---- predicates ----
@dataclass(frozen=True)
class HingeNear(Predicate):
    """|hinge - goal angle| <= angle_tol."""

    angle_tol: float = math.radians(10.0)

    def __call__(self, obs, goal, infos=None):
        return np.abs(np.asarray(obs)[..., OBS_HINGE] - goal["angle"]) <= self.angle_tol


@dataclass(frozen=True)
class HingeAtMost(Predicate):
    """hinge <= close_tol (the door is shut)."""

    close_tol: float = 0.35

    def __call__(self, obs, goal, infos=None):
        return np.asarray(obs)[..., OBS_HINGE] <= self.close_tol


@dataclass(frozen=True)
class HingeAtLeast(Predicate):
    """hinge >= threshold: the env's own per-step `success` (1.35 rad), computed from the observation."""

    threshold: float = D4RL_SUCCESS_HINGE

    def __call__(self, obs, goal, infos=None):
        return np.asarray(obs)[..., OBS_HINGE] >= self.threshold


# ---- model edit ----
@dataclass(frozen=True)
class WidenHinge(ModelEdit):
    """Set the range of joint `door_hinge` to [0, upper] rad."""

    upper: float = WIDE_HINGE_LIMIT

    def apply(self, env) -> None:
        u = env.unwrapped
        jid = u._model_names.joint_name2id["door_hinge"]
        u.model.jnt_range[jid] = (0.0, self.upper)

    def describe(self) -> str:
        return f"door_hinge range [0, 1.57] -> [0, {self.upper:g}] rad ({math.degrees(self.upper):.0f} deg)"


# ---- goals ----
@dataclass(frozen=True)
class DoorGoalSpace(GoalSpace):
    """A fixed target hinge angle; `start_angle` (if set) opens the door to that angle at reset (latch released)."""

    angle: float
    start_angle: float | None = None

    @property
    def description(self) -> str:  # type: ignore[override]
        s = f"hinge angle {self.angle:.4f} rad ({math.degrees(self.angle):.0f} deg), fixed (the seed only moves the door frame)"
        if self.start_angle is not None:
            s += f"; door starts open at start_angle={self.start_angle:g} rad with the latch released (0)"
        return s + "; goal_vector = [angle]"

    def sample(self, rng):
        g = {"angle": float(self.angle)}
        if self.start_angle is not None:
            g["start_angle"] = float(self.start_angle)
        return g

    def vector(self, goal):
        return np.array([goal["angle"]], dtype=np.float64)

    def apply(self, env, goal, obs, info):
        if goal.get("start_angle") is None:
            return obs
        u = env.unwrapped
        st = u.get_env_state()
        st = {k: np.asarray(st[k], dtype=np.float64).copy() for k in ("qpos", "qvel", "door_body_pos")}
        st["qpos"][QPOS_HINGE] = goal["start_angle"]
        st["qpos"][QPOS_LATCH] = 0.0
        st["qvel"][:] = 0.0
        u.set_env_state(st)  # what reset(options={"initial_state_dict": st}) does after its reset
        return u._get_obs()

    def from_episode(self, episode):
        # Door data carries no per-episode goal: every door episode is scored against this task's goal.
        return self.sample(None)


# ---- the family ----
def problem_parts(f) -> ProblemParts:
    """Energy -|hinge - angle|, condition angle - hinge, inpaint hinge = angle; contact distance |palm - handle|."""
    hinge = field_slice(f, "hinge")
    off = field_slice(f, "palm_minus_handle")

    def energy(states, goal):
        return -(states[..., hinge][..., 0] - goal[:, None, 0]).abs().mean(dim=1)

    def condition(obs, goal):
        return goal[:, :1] - obs[:, hinge]

    def inpaint(goal):
        return list(range(hinge.start, hinge.stop)), goal[:, :1]

    def contact_distance(states):
        return smooth_norm(states[..., off])

    roles = {
        "hand": ("hand_joints", "palm"),
        "palm": ("palm",),
        "contact": ("handle",),
        "contact_offset": ("palm_minus_handle",),
        "object": ("latch", "hinge"),
        "goal_quantity": ("hinge",),
        "fingers": ("fingers",),
        "wrist": ("wrist",),
    }
    # object_free_change: the 99th percentile of the per-step |change| of latch and hinge over the moving steps
    # of 2000 episodes of the 5000-episode DAPG door set (0.178 and 0.094 rad): changes the demonstrations make
    # are free, faster ("ghost") ones are penalised. derive_encodings: the handle, palm - handle and open flag
    # follow hinge and latch.
    return ProblemParts((), roles, energy, condition, inpaint, contact_distance, cond_dim=1,
                        derive_encodings=angle_encodings, object_free_change=(0.178, 0.094))


def _door_palm(model, data, obs):
    return site_position(model, data, "S_grasp") - obs[29:32]


FAMILY = EnvFamily(
    name="door",
    action_dim=DOOR_DATA.action_dim,
    problem=problem_parts,
    guidance_scale=1000.0,  # door angles span ~1.5 rad: the middle of the paper's {500, 1000, 2000}
    cond_dp="decision_diffuser",
    adroit=DOOR_DATA,
    data_task="door_open90",  # door data carries no goal: every episode is labelled with the open-90 angle
    ghost=GhostMap(copies=((0, 1, 27), (27, 29, 1), (28, 28, 1)),
                   fits=(Fit((0,), (29, 30, 31), _door_palm),), derived=tuple(range(32, 39))),
    paper_hz=5.04,
    paper_efficiency_horizons=(32, 32),  # the paper's efficiency section executes 32 on the door
    heldout_dataset=HELDOUT_DATASET_ID,
)


def _d4rl_rule() -> CountSteps:
    return CountSteps(HingeAtLeast(D4RL_SUCCESS_HINGE), min_steps=25)


def door_open_task(angle_deg: float, task_id: str | None = None) -> TaskSpec:
    """Open the door to `angle_deg` degrees and hold it there at the end of the episode."""
    angle_deg = float(angle_deg)
    tol = HingeNear().angle_tol
    max_deg = math.degrees(WIDE_HINGE_LIMIT - tol)
    if not (0.0 < angle_deg <= max_deg):
        raise ValueError(f"door angle must be in (0, {max_deg:.0f}] degrees, got {angle_deg:g}")
    theta = math.radians(angle_deg)
    widen = angle_deg > 90.0
    if task_id is None:
        task_id = f"door_open@{angle_deg:g}"
    alt = (
        ("d4rl", _d4rl_rule()),
        ("env_flag_d4rl", CountSteps(InfoFlag("success"), min_steps=25)),
    ) if angle_deg == 90.0 else ()
    return TaskSpec(
        id=task_id,
        description=f"open the door to {angle_deg:g} deg and hold it there"
        + (" (hinge range widened)" if widen else ""),
        env_id=ENV_ID,
        max_episode_steps=MAX_STEPS,
        goal_space=DoorGoalSpace(angle=theta),
        rule=HoldAtEnd(HingeNear(), hold_steps=10),
        layout=LAYOUT,
        family=FAMILY,
        dataset_id=DATASET_ID,
        model_edits=(WidenHinge(),) if widen else (),
        alt_rules=alt,
        paper=f"Table 1, Open {angle_deg:g} deg; trained on open-90 data only" if angle_deg in PAPER_ANGLES else
        "not in the paper (any-angle door goal)",
    )


DOOR_CLOSE = TaskSpec(
    id="door_close",
    description="close a door that starts open at 1.0 rad (reversal of the open-90 training task)",
    env_id=ENV_ID,
    max_episode_steps=MAX_STEPS,
    goal_space=DoorGoalSpace(angle=0.0, start_angle=1.0),
    rule=HoldAtEnd(HingeAtMost(close_tol=0.35), hold_steps=10),
    layout=LAYOUT,
    family=FAMILY,
    dataset_id=DATASET_ID,
    alt_rules=(("latched", HoldAtEnd(HingeAtMost(close_tol=0.05), hold_steps=10)),),
    paper="Table 1, Close Door; start angle and closing criterion not stated",
)

_ANGLE_ID = re.compile(r"^door_open@(\d+(?:\.\d+)?)$")


def parse(task_id: str) -> TaskSpec | None:
    """`door_open@45` -> a door task at 45 deg (the paper's angles map to their canonical ids)."""
    m = _ANGLE_ID.match(task_id)
    if m is None:
        return None
    angle = float(m.group(1))
    if angle in PAPER_ANGLES:
        return door_open_task(angle, task_id=f"door_open{int(angle)}")
    return door_open_task(angle)


TASKS = (*(door_open_task(a, task_id=f"door_open{a}") for a in PAPER_ANGLES), DOOR_CLOSE)
