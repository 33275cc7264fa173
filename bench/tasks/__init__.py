"""Registry of the paper's 14 tasks (plus any-angle door goals `door_open@<degrees>`) and of any task module added.

A task module is one file that defines its env family (`FAMILY`, an `EnvFamily`) and its tasks (`TASKS`, each a
`TaskSpec` whose `family` is that family), and optionally `parse(task_id) -> TaskSpec | None` for parametric ids.
The paper's modules come first, in the paper's order; every other module of this folder that defines `TASKS` is
registered after them (alphabetically), then the modules named in the environment variable `DEXBENCH_TASK_MODULES`
(comma-separated dotted names, for task modules kept outside this repository; sweep workers inherit it), and any
module given to `register_module`. See docs/tasks.md, "Adding a task".
"""
from __future__ import annotations

import importlib
import os
import pkgutil
from types import ModuleType

from bench.tasks.base import GoalSpace, HalfSplit, StateLayout, TaskSpec, goal_rng
from bench.tasks.family import EnvFamily, Horizons
from bench.tasks.rules import SuccessRule

PAPER_MODULES = ("door", "pen", "hammer", "relocate", "block")
NOT_TASK_MODULES = ("base", "family", "ghost_layout", "rules", "wrapper")
MODULES_ENV = "DEXBENCH_TASK_MODULES"

_REGISTRY: dict[str, TaskSpec] = {}
_FAMILIES: dict[str, EnvFamily] = {}
_PARSERS: list = []  # parametric ids: parsers return a TaskSpec or None
_REGISTERED: list[str] = []  # module names, in registration order


class UnknownTaskError(ValueError):
    pass


def _add_family(family: EnvFamily, where: str) -> None:
    known = _FAMILIES.get(family.name)
    if known is not None and known is not family:
        raise RuntimeError(f"{where}: env family {family.name!r} is already declared by another module")
    _FAMILIES[family.name] = family


def register_module(module: ModuleType | str) -> ModuleType:
    """Register the tasks (and their families, and `parse` if any) of a task module; a dotted name is imported.
    Registering the same module twice does nothing."""
    if isinstance(module, str):
        module = importlib.import_module(module)
    if module.__name__ in _REGISTERED:
        return module
    tasks = getattr(module, "TASKS", None)
    if not tasks:
        raise ValueError(f"task module {module.__name__} defines no TASKS")
    family = getattr(module, "FAMILY", None)
    if family is not None:
        _add_family(family, module.__name__)
    for task in tasks:
        if task.id in _REGISTRY:
            raise RuntimeError(f"duplicate task id {task.id} (in {module.__name__})")
        _add_family(task.family, module.__name__)
    for task in tasks:
        _REGISTRY[task.id] = task
    if callable(getattr(module, "parse", None)):
        _PARSERS.append(module.parse)
    _REGISTERED.append(module.__name__)
    return module


def task_module_names(paths, prefix: str) -> list[str]:
    """Dotted names of the modules under `paths` that may hold tasks: the paper's first, then the others
    alphabetically (private modules, `__main__` and the registry's own building blocks left out)."""
    found = sorted(m.name for m in pkgutil.iter_modules(paths)
                   if not m.ispkg and not m.name.startswith("_") and m.name not in NOT_TASK_MODULES)
    ordered = [n for n in PAPER_MODULES if n in found] + [n for n in found if n not in PAPER_MODULES]
    return [prefix + n for n in ordered]


def _register_all() -> None:
    for name in task_module_names(__path__, __name__ + "."):
        module = importlib.import_module(name)
        if getattr(module, "TASKS", None):
            register_module(module)
    for name in filter(None, (n.strip() for n in os.environ.get(MODULES_ENV, "").split(","))):
        register_module(name)


def task_ids() -> tuple[str, ...]:
    return tuple(_REGISTRY)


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
        f"unknown task {task_id!r}; valid ids: {', '.join(_REGISTRY)} (and door_open@<degrees>, e.g. door_open@45)"
    )


def list_tasks() -> list[TaskSpec]:
    return list(_REGISTRY.values())


def get_family(name: str) -> EnvFamily:
    try:
        return _FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown env family {name!r}; known: {', '.join(_FAMILIES)}") from None


def list_families() -> list[EnvFamily]:
    """The declared env families, in registration order (the paper's first)."""
    return list(_FAMILIES.values())


_register_all()
TASK_IDS: tuple[str, ...] = task_ids()  # the tasks registered at import (the paper's 14 and any in this folder)

__all__ = [
    "TASK_IDS",
    "EnvFamily",
    "GoalSpace",
    "HalfSplit",
    "Horizons",
    "StateLayout",
    "SuccessRule",
    "TaskSpec",
    "UnknownTaskError",
    "get_family",
    "get_task",
    "goal_rng",
    "list_families",
    "list_tasks",
    "register_module",
    "task_ids",
]
