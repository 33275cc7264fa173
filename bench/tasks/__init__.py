"""Registry of the paper's 14 tasks (plus any-angle door goals `door_open@<degrees>`).

Adding a task: write (or extend) a module that defines a `TaskSpec` and lists it in its `TASKS`, then add the
module to `_MODULES` below.
"""
from __future__ import annotations

from bench.tasks import block, door, hammer, pen, relocate
from bench.tasks.base import GoalSpace, HalfSplit, StateLayout, TaskSpec, goal_rng
from bench.tasks.rules import SuccessRule

_MODULES = (door, pen, hammer, relocate, block)

_REGISTRY: dict[str, TaskSpec] = {}
for _m in _MODULES:
    for _t in _m.TASKS:
        if _t.id in _REGISTRY:
            raise RuntimeError(f"duplicate task id {_t.id}")
        _REGISTRY[_t.id] = _t

TASK_IDS: tuple[str, ...] = tuple(_REGISTRY)

# Parametric ids: parsers return a TaskSpec or None.
_PARSERS = (door.parse,)


class UnknownTaskError(ValueError):
    pass


def get_task(task_id: str) -> TaskSpec:
    if task_id in _REGISTRY:
        return _REGISTRY[task_id]
    for parse in _PARSERS:
        try:
            task = parse(task_id)
        except ValueError as e:
            raise UnknownTaskError(f"bad task id {task_id!r}: {e}") from None
        if task is not None:
            return task
    raise UnknownTaskError(
        f"unknown task {task_id!r}; valid ids: {', '.join(TASK_IDS)} (and door_open@<degrees>, e.g. door_open@45)"
    )


def list_tasks() -> list[TaskSpec]:
    return [_REGISTRY[i] for i in TASK_IDS]


__all__ = [
    "TASK_IDS",
    "GoalSpace",
    "HalfSplit",
    "StateLayout",
    "SuccessRule",
    "TaskSpec",
    "UnknownTaskError",
    "get_task",
    "goal_rng",
    "list_tasks",
]
