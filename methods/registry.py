"""Method ids -> planner classes and their default configurations.

Every id is one ``register(id, "module:Class", description, **config)`` line; variants are configurations of the
same module (``diffuser_inpaint`` is ``Diffuser`` with ``goal_mode="inpaint"``). Classes are imported lazily by
dotted path, so a module that is missing or broken only breaks its own ids. An entry may instead ``select`` another
id from the problem (``cond_dp``: the paper's "Conditional DP" column, from ``problem.extras["cond_dp"]``).

What the bench calls::

    planner = build_planner("diffuser", problem, dim=8)      # overrides are config fields; seed torch first
    config = method_config("diffuser", problem, dim=8)       # the config it would get (e.g. for CheckpointMeta)
    meta = checkpoint_meta(type(planner), planner.config, dataset_id, dataset_hash, preset)  # methods.planner
    planner.fit(data, train_config, run_dir, meta)
    plan = planner.plan(obs, goal, history=..., sampler="ddpm", steps=None, generator=g, horizon=None)

``planner.method_id`` is the id it was built as (``cond_dp`` stays ``cond_dp``; ``planner.resolved_method_id`` says
which entry built it, e.g. ``decision_diffuser``). The checkpoint identity uses the planner class's family id and
the config minus its sampling-only fields, so ``cond_dp`` on the door reuses ``decision_diffuser``'s model and the
DexHandDiff ablation variants that differ only in guidance share one model.
"""
from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from methods.base import PlanningProblem
from methods.planner import Planner, PlannerConfig

__all__ = [
    "METHODS",
    "MethodEntry",
    "UnknownMethodError",
    "build_planner",
    "get_method",
    "list_methods",
    "method_config",
    "register",
]


class UnknownMethodError(ValueError):
    pass


@dataclass(frozen=True)
class MethodEntry:
    id: str
    target: str | None  # "package.module:ClassName" (None for selecting entries)
    description: str
    config: Mapping[str, Any] = field(default_factory=dict)  # overrides of the class's Config defaults
    select: Callable[[PlanningProblem], str] | None = None  # problem -> another method id

    def resolve(self, problem: PlanningProblem | None) -> "MethodEntry":
        """The entry that actually builds the planner (follows ``select``)."""
        if self.select is None:
            return self
        if problem is None:
            raise ValueError(f"method {self.id!r} picks its planner from the problem; pass one")
        return get_method(self.select(problem)).resolve(problem)

    def planner_class(self) -> type[Planner]:
        if self.target is None:
            raise TypeError(f"method {self.id!r} has no class of its own (it selects one from the problem)")
        module_name, _, cls_name = self.target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as e:
            raise ImportError(f"method {self.id!r}: cannot import {module_name} ({e})") from e
        try:
            return getattr(module, cls_name)
        except AttributeError:
            raise ImportError(f"method {self.id!r}: {module_name} has no {cls_name}") from None

    def make_config(self, defaults: Mapping[str, Any] | None = None, **overrides) -> PlannerConfig:
        """The config: class defaults, then ``defaults`` where the config has such a field (a preset's model size
        means nothing to a planner without a U-Net), then this entry's settings, then ``overrides`` (strict: an
        unknown field is an error)."""
        cls = self.planner_class()
        config_cls = cls.Config
        valid = {f.name for f in dataclasses.fields(config_cls)}
        values = {**{k: v for k, v in (defaults or {}).items() if k in valid}, **self.config, **overrides}
        unknown = sorted(set(values) - valid)
        if unknown:
            raise TypeError(
                f"method {self.id!r} ({config_cls.__name__}) has no config field(s) {', '.join(unknown)}; "
                f"valid fields: {', '.join(sorted(valid))}"
            )
        if isinstance(values.get("dim_mults"), list):
            values["dim_mults"] = tuple(values["dim_mults"])
        return config_cls(**values)


METHODS: dict[str, MethodEntry] = {}


def register(method_id: str, target: str | None, description: str, *,
             select: Callable[[PlanningProblem], str] | None = None, **config) -> MethodEntry:
    if method_id in METHODS:
        raise ValueError(f"method id {method_id!r} is already registered")
    if (target is None) == (select is None):
        raise ValueError(f"method {method_id!r}: give exactly one of a target class and a select function")
    entry = MethodEntry(method_id, target, description, dict(config), select)
    METHODS[method_id] = entry
    return entry


def get_method(method_id: str) -> MethodEntry:
    try:
        return METHODS[method_id]
    except KeyError:
        raise UnknownMethodError(
            f"unknown method {method_id!r}; valid ids: {', '.join(METHODS)}"
        ) from None


def list_methods() -> list[MethodEntry]:
    return list(METHODS.values())


def method_config(method_id: str, problem: PlanningProblem | None = None, *,
                  defaults: Mapping[str, Any] | None = None, **overrides) -> PlannerConfig:
    return get_method(method_id).resolve(problem).make_config(defaults, **overrides)


def build_planner(method_id: str, problem: PlanningProblem, *, defaults: Mapping[str, Any] | None = None,
                  **overrides) -> Planner:
    """A fresh (untrained) planner for ``problem``; ``defaults`` (a preset's planner settings) apply where the
    config has the field, ``overrides`` are config fields. Seed torch before calling for a reproducible
    initialisation."""
    return planner_of(get_method(method_id).resolve(problem), method_id, problem, defaults=defaults, **overrides)


def planner_of(entry, method_id: str, problem: PlanningProblem, *, defaults: Mapping[str, Any] | None = None,
               **overrides) -> Planner:
    """`build_planner` for an entry already resolved for ``problem`` (the harness resolves names once)."""
    planner = entry.planner_class()(entry.make_config(defaults, **overrides), problem)
    planner.method_id = method_id
    planner.resolved_method_id = entry.id
    return planner


# ---------------------------------------------------------------------------------------------------------------
# The paper's "Conditional DP" column: the planner is the env family's choice (`EnvFamily.cond_dp` in
# bench/tasks/<env>.py), which the problem carries.
# ---------------------------------------------------------------------------------------------------------------
def _cond_dp_select(problem: PlanningProblem) -> str:
    choice = (problem.extras or {}).get("cond_dp")
    if not choice:
        raise ValueError(
            f"cond_dp: the problem of task {problem.task_id!r} names no Conditional-DP choice; set "
            "problem.extras['cond_dp'] to a method id (bench.problem sets it from the task's env family)"
        )
    return choice


# ---------------------------------------------------------------------------------------------------------------
# Baselines (methods/diffuser.py, methods/decision_diffuser.py, methods/diffusion_policy.py)
# ---------------------------------------------------------------------------------------------------------------
register("diffuser", "methods.diffuser:Diffuser",
         "Diffuser: state diffusion, goal by reward-gradient guidance (goal_energy), inverse-dynamics actions",
         goal_mode="guide")
register("diffuser_inpaint", "methods.diffuser:Diffuser",
         "Diffuser: state diffusion, goal dims inpainted at the final planned state, inverse-dynamics actions",
         goal_mode="inpaint")
register("decision_diffuser", "methods.decision_diffuser:DecisionDiffuser",
         "Decision Diffuser: state diffusion with classifier-free goal-difference condition (w=1.2), inverse dynamics")
register("diffusion_policy", "methods.diffusion_policy:DiffusionPolicy",
         "Diffusion Policy: action diffusion conditioned on 2 observations + goal difference, 8 actions executed")
register("cond_dp", None,
         "Conditional DP (paper column): Decision Diffuser on door/hammer/relocate, Diffusion Policy on pen/block",
         select=_cond_dp_select)

# ---------------------------------------------------------------------------------------------------------------
# DexHandDiff and its ablations (methods/dexhanddiff.py): one register(...) line per variant
# ---------------------------------------------------------------------------------------------------------------
register("dexhanddiff", "methods.dexhanddiff:DexHandDiff", "DexHandDiff: joint S&A diffusion, dynamics model, dual-phase composed guidance")
register("dexhanddiff_disc", "methods.dexhanddiff:DexHandDiff", "DexHandDiff -disc.: goal dims inpainted at the final step, no guidance", guide="inpaint", dynamics_guide=False)
register("noguide", "methods.dexhanddiff:DexHandDiff", "Ablation No-guide: state-only diffusion + inverse dynamics, no guidance", joint=False, guide="none", dynamics_guide=False)
register("dyn_guide", "methods.dexhanddiff:DexHandDiff", "Ablation Dyn-guide: state-only diffusion + inverse dynamics, goal + dynamics guidance", joint=False, guide="goal", dynamics_guide=True)
register("joint_sa", "methods.dexhanddiff:DexHandDiff", "Ablation Joint S&A: joint S&A diffusion, naive goal guidance", guide="goal", dynamics_guide=False)
register("dyn_joint", "methods.dexhanddiff:DexHandDiff", "Ablation Dyn+Joint: joint S&A diffusion, goal + dynamics guidance, no dual phase", guide="goal", dynamics_guide=True)
register("naive_guide", "methods.dexhanddiff:DexHandDiff", "LLM ablation Naive Guide: joint S&A diffusion, goal guidance on the object state only", guide="naive", dynamics_guide=False)

# ---------------------------------------------------------------------------------------------------------------
# Not in the paper (methods/bc.py): the example planner of docs/planners.md
# ---------------------------------------------------------------------------------------------------------------
register("bc", "methods.bc:BehaviourCloning", "Behaviour cloning (not in the paper): MLP from observation + goal condition to a chunk of actions")
