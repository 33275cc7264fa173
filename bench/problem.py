"""`planning_problem(task)`: what a task tells a planner (`methods.base.PlanningProblem`), for every task id.

Everything is built from the task's own named observation layout and its env family's `ProblemParts`
(`EnvFamily.problem` in `bench/tasks/<env>.py`): a few extra named slices that guidance needs and the task layout
does not name (e.g. `wrist` / `fingers` of the pen and block hands), the roles, and the goal functions. All goal
functions are differentiable torch functions in *physical* units (rad, m, unit vectors, quaternions):

* ``goal_energy(states (B,H,S), goal (B,G)) -> (B,)``: a reward, higher is better, averaged over the horizon;
* ``goal_condition(obs (B,S), goal (B,G)) -> (B,C)``: the goal difference ``target - current`` of the goal quantity
  (the paper's "goal difference", e.g. target angle - hinge angle for the door);
* ``goal_inpaint(goal (B,G)) -> (dims, values (B,k))``: the state entries to fix at the plan's last step.

docs/protocol.md has each family's functions in a table. ``extras["contact_distance"]`` gives the hand-to-contact
distance for every env as a differentiable ``(B,H,S) -> (B,H)`` function, so guidance needs no per-env code, and
``extras["cond_dp"]`` the family's choice behind the paper's "Conditional DP" column (methods know no families).

Block observations are dicts: the state is the flat ``observation`` entry (61 values); the goal vector is the
``desired_goal`` quaternion (w, x, y, z), i.e. ``desired_goal[3:7]`` (the env ignores the goal position).
"""
from __future__ import annotations

from methods.base import PlanningProblem

CONTACT_THRESHOLD = 0.1  # m; the paper's dual-phase switch distance


def env_family(task) -> str:
    """door / hammer / pen / relocate / block: the env a task runs on (its training-data family)."""
    return task.family.name


def planning_problem(task, *, max_episode_steps: int | None = None) -> PlanningProblem:
    """The `PlanningProblem` of a task (a `TaskSpec` or a task id)."""
    if isinstance(task, str):
        from bench.tasks import get_task

        task = get_task(task)
    family = task.family
    layout = task.layout
    fields = {n: (a, b) for n, a, b in layout.fields}
    parts = family.problem(fields)
    for n, a, b in parts.extra_fields:
        fields.setdefault(n, (a, b))
    for role, members in parts.roles.items():
        for m in members:
            if m not in fields:
                raise RuntimeError(f"{task.id}: role {role!r} names unknown field {m!r}")
    goal_dim = len(task.goal_vector(task.sample_goal_for_seed(0)))
    return PlanningProblem(
        task_id=task.id,
        obs_dim=layout.obs_dim,
        action_dim=int(family.action_dim),
        goal_dim=goal_dim,
        cond_dim=parts.cond_dim,
        fields=fields,
        roles=dict(parts.roles),
        goal_energy=parts.energy,
        goal_condition=parts.condition,
        goal_inpaint=parts.inpaint,
        in_hand=parts.in_hand,
        contact_threshold=CONTACT_THRESHOLD,
        guidance_scale=family.guidance_scale,
        max_episode_steps=int(max_episode_steps or task.max_episode_steps),
        extras={
            "env": family.name,
            "env_family": family.name,
            "cond_dp": family.cond_dp,
            "obs_key": layout.obs_key,
            "contact_distance": parts.contact_distance,
            **({"derive_encodings": parts.derive_encodings} if parts.derive_encodings is not None else {}),
            **({"object_free_change": parts.object_free_change} if parts.object_free_change is not None else {}),
        },
    )


__all__ = ["CONTACT_THRESHOLD", "env_family", "planning_problem"]
