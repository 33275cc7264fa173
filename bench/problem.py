"""`planning_problem(task)`: what a task tells a planner (`methods.base.PlanningProblem`), for every task id.

Everything is built from the task's own named observation layout (`bench/tasks/<env>.py`), plus a few extra named
slices that guidance needs and the task layout does not name (e.g. `wrist` / `fingers` of the pen and block hands).
All goal functions are differentiable torch functions in *physical* units (rad, m, unit vectors, quaternions):

* ``goal_energy(states (B,H,S), goal (B,G)) -> (B,)``: a reward, higher is better, averaged over the horizon;
* ``goal_condition(obs (B,S), goal (B,G)) -> (B,C)``: the goal difference ``target - current`` of the goal quantity
  (the paper's "goal difference", e.g. target angle - hinge angle for the door);
* ``goal_inpaint(goal (B,G)) -> (dims, values (B,k))``: the state entries to fix at the plan's last step.

Per env (see docs/protocol.md for the table):

| env | goal vector | energy | condition | inpaint |
|---|---|---|---|---|
| door | [angle] | -abs(hinge - angle) | angle - hinge | hinge = angle |
| hammer | [target_depth] | -abs(insertion - depth) | depth - insertion | insertion = depth |
| pen | target axis (3) | cos(pen axis, target axis) | target axis - pen axis | pen axis = target, pen-target axis = 0 |
| relocate | target xyz (3) | -norm(ball - target) (obs[36:39]) | -(ball - target) | ball - target = 0 |
| block | goal quaternion (4) | -(1 - abs(<q, q_goal>)) | q_goal - q (q sign-aligned) | object quaternion = q_goal |

Relocate observes no absolute positions, only palm - ball, palm - target and ball - target: its energy and condition
read the relative vectors (the goal vector is then not needed at planning time: the env's target is already in the
observation), and the hand-to-contact distance is ``norm(obs[30:33])``. ``extras["contact_distance"]`` gives that
distance for every env as a differentiable ``(B,H,S) -> (B,H)`` function, so guidance needs no per-env code.

Block observations are dicts: the state is the flat ``observation`` entry (61 values); the goal vector is the
``desired_goal`` quaternion (w, x, y, z), i.e. ``desired_goal[3:7]`` (the env ignores the goal position).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from methods.base import PlanningProblem

# Guidance scales (the paper selects alpha from {500, 1000, 2000} per task "based on empirical performance" and
# does not say which). Our starting picks, to be tuned on held-out (tune-split) goals only:
# the energies are in physical units, so tasks whose goal quantity spans a small physical range (the nail moves
# 0.08 m, the ball ~0.3 m) get the larger scale; door angles (~1.5 rad) the middle one; the in-hand tasks (pen
# cosine, block quaternion alignment; O(1) ranges, and the object is held from the first step, so guidance acts
# on the whole plan) the smallest.
GUIDANCE_SCALES: dict[str, float] = {
    "door": 1000.0,
    "hammer": 2000.0,
    "pen": 500.0,
    "relocate": 2000.0,
    "block": 500.0,
}

CONTACT_THRESHOLD = 0.1  # m; the paper's dual-phase switch distance

_EPS = 1e-8


def _norm(x: torch.Tensor) -> torch.Tensor:
    """Smooth L2 norm over the last axis (finite gradient at 0; differs from the norm by < 1e-6 m)."""
    return torch.sqrt((x * x).sum(-1) + 1e-12)


def _field(layout_fields: dict, name: str) -> slice:
    a, b = layout_fields[name]
    return slice(a, b)


# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _EnvProblem:
    """The per-env part: extra fields/roles and the three goal functions (built from the field map)."""

    extra_fields: tuple[tuple[str, int, int], ...]
    roles: dict[str, tuple[str, ...]]
    energy: Callable
    condition: Callable
    inpaint: Callable
    contact_distance: Callable
    cond_dim: int
    in_hand: bool = False
    # (states (..., S), current observation (B, S)) -> states with every entry that is a function of others
    # re-derived (guidance moves them together: DexHandDiff's consistent_encodings); None where none is
    derive_encodings: Callable | None = None
    object_free_change: tuple[float, ...] | None = None  # per object dim: change per step the penalty leaves free


def _door(f) -> _EnvProblem:
    hinge = _field(f, "hinge")
    off = _field(f, "palm_minus_handle")

    def energy(states, goal):
        return -(states[..., hinge][..., 0] - goal[:, None, 0]).abs().mean(dim=1)

    def condition(obs, goal):
        return goal[:, :1] - obs[:, hinge]

    def inpaint(goal):
        return list(range(hinge.start, hinge.stop)), goal[:, :1]

    def contact_distance(states):
        return _norm(states[..., off])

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
    from bench.tasks.door import angle_encodings  # the handle, palm - handle and open flag follow hinge and latch

    # object_free_change: the 99th percentile of the per-step |change| of latch and hinge over the moving steps
    # of 2000 episodes of the 5000-episode DAPG door set (0.178 and 0.094 rad): changes the demonstrations make
    # are free, faster ("ghost") ones are penalised
    return _EnvProblem((), roles, energy, condition, inpaint, contact_distance, cond_dim=1,
                       derive_encodings=angle_encodings, object_free_change=(0.178, 0.094))


def _hammer(f) -> _EnvProblem:
    nail = _field(f, "nail_insertion")
    palm, handle = _field(f, "palm"), _field(f, "hammer_pos")

    def energy(states, goal):
        return -(states[..., nail][..., 0] - goal[:, None, 0]).abs().mean(dim=1)

    def condition(obs, goal):
        return goal[:, :1] - obs[:, nail]

    def inpaint(goal):
        return list(range(nail.start, nail.stop)), goal[:, :1]

    def contact_distance(states):
        return _norm(states[..., palm] - states[..., handle])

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
    return _EnvProblem((), roles, energy, condition, inpaint, contact_distance, cond_dim=1)


def _pen(f) -> _EnvProblem:
    axis, diff = _field(f, "pen_axis"), _field(f, "pen_minus_target_axis")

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

    def contact_distance(states):  # in hand from the start: always in the object phase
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
    return _EnvProblem(extra, roles, energy, condition, inpaint, contact_distance, cond_dim=3, in_hand=True)


def _relocate(f) -> _EnvProblem:
    pb, bt = _field(f, "palm_minus_ball"), _field(f, "ball_minus_target")

    def energy(states, goal):  # the target is in the observation (ball - target); goal vector not needed
        return -states[..., bt].norm(dim=-1).mean(dim=1)

    def condition(obs, goal):  # target - ball
        return -obs[:, bt]

    def inpaint(goal):
        return list(range(bt.start, bt.stop)), torch.zeros(goal.shape[0], 3, dtype=goal.dtype, device=goal.device)

    def contact_distance(states):
        return _norm(states[..., pb])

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
    return _EnvProblem((), roles, energy, condition, inpaint, contact_distance, cond_dim=3)


def _block(f) -> _EnvProblem:
    quat = _field(f, "object_quat")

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
    return _EnvProblem(extra, roles, energy, condition, inpaint, contact_distance, cond_dim=4, in_hand=True)


_BUILDERS = {"door": _door, "hammer": _hammer, "pen": _pen, "relocate": _relocate, "block": _block}


def env_family(task) -> str:
    """door / hammer / pen / relocate / block: the env a task runs on (its training-data family)."""
    fam = task.train_data
    if fam not in _BUILDERS:
        raise ValueError(f"task {task.id}: no planning problem for env family {fam!r}")
    return fam


def _action_dim(task) -> int:
    from data_collection.adroit_specs import ADROIT_SPECS

    fam = env_family(task)
    if fam == "block":
        return 20
    return int(ADROIT_SPECS[fam].action_dim)


def planning_problem(task, *, max_episode_steps: int | None = None) -> PlanningProblem:
    """The `PlanningProblem` of a task (a `TaskSpec` or a task id)."""
    if isinstance(task, str):
        from bench.tasks import get_task

        task = get_task(task)
    fam = env_family(task)
    layout = task.layout
    fields = {n: (a, b) for n, a, b in layout.fields}
    env = _BUILDERS[fam](fields)
    for n, a, b in env.extra_fields:
        fields.setdefault(n, (a, b))
    for role, members in env.roles.items():
        for m in members:
            if m not in fields:
                raise RuntimeError(f"{task.id}: role {role!r} names unknown field {m!r}")
    goal_dim = len(task.goal_vector(task.sample_goal_for_seed(0)))
    return PlanningProblem(
        task_id=task.id,
        obs_dim=layout.obs_dim,
        action_dim=_action_dim(task),
        goal_dim=goal_dim,
        cond_dim=env.cond_dim,
        fields=fields,
        roles=dict(env.roles),
        goal_energy=env.energy,
        goal_condition=env.condition,
        goal_inpaint=env.inpaint,
        in_hand=env.in_hand,
        contact_threshold=CONTACT_THRESHOLD,
        guidance_scale=GUIDANCE_SCALES[fam],
        max_episode_steps=int(max_episode_steps or task.max_episode_steps),
        extras={
            "env": fam,
            "env_family": fam,
            "obs_key": layout.obs_key,
            "contact_distance": env.contact_distance,
            **({"derive_encodings": env.derive_encodings} if env.derive_encodings is not None else {}),
            **({"object_free_change": env.object_free_change} if env.object_free_change is not None else {}),
        },
    )


__all__ = ["CONTACT_THRESHOLD", "GUIDANCE_SCALES", "env_family", "planning_problem"]
