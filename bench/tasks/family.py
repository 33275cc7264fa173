"""`EnvFamily`: what every task of one environment family shares, declared in the family's own task module.

A family is the env a task runs on and the data it trains on (door, pen, hammer, relocate, block). Everything the
harness knows about it lives here, so a task module is complete on its own: the planning problem's goal functions
(`ProblemParts`), the per-family guidance scale, the inference horizons, the paper's "Conditional DP" choice, the
action size, the training data (an Adroit collection spec or a locally built set), which task labels the recorded
episodes, the ghost-state map of the film, and the paper's efficiency-section settings.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from bench.tasks.ghost_layout import GhostMap


@dataclass(frozen=True)
class Horizons:
    plan_horizon: int  # length of the plan requested from the planner
    replan_every: int  # actions executed before replanning (receding horizon)


# Every family plans at the training horizon (32) and executes 8 (docs/protocol.md, "Horizons", has the paper's
# values and why these differ). The U-Net halves the horizon three times, so an 8-step plan reaches its deepest
# level at one position, a length it never saw in training (measured on held-out door goals: results/cpu/README.md,
# "The inference horizon"). The efficiency table's door setting is `--plan-horizon 32 --replan-every 32`.
PROTOCOL_HORIZONS = Horizons(32, 8)


@dataclass(frozen=True)
class ProblemParts:
    """The family's part of a `methods.base.PlanningProblem`: extra named slices and roles, and the goal functions
    (differentiable torch functions in physical units; see `bench.problem`)."""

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


def field_slice(fields: Mapping[str, tuple[int, int]], name: str) -> slice:
    a, b = fields[name]
    return slice(a, b)


def smooth_norm(x):
    """Smooth L2 norm over the last axis (finite gradient at 0; differs from the norm by < 1e-6 m)."""
    return ((x * x).sum(-1) + 1e-12).sqrt()


@dataclass(frozen=True)
class EnvFamily:
    name: str  # what `TaskSpec.train_data` says, and the family's name in model keys and stores
    action_dim: int
    problem: Callable[[Mapping[str, tuple[int, int]]], ProblemParts]  # layout fields -> the goal functions
    # The paper selects the guidance scale alpha from {500, 1000, 2000} per task "based on empirical performance"
    # and does not say which; each family's pick (to tune on held-out goals only) is in its module.
    guidance_scale: float
    cond_dp: str  # method id behind the paper's "Conditional DP" column for this family
    horizons: Horizons = PROTOCOL_HORIZONS
    # Training data: the Adroit collection spec (`data_collection.adroit_specs`), read by family name from Minari /
    # the DAPG regeneration / human demos; None for a set built locally under `TaskSpec.dataset_id`
    adroit: Any = None
    data_hint: str = ""  # how to build a local set that is missing (adroit None)
    data_task: str | None = None  # the task whose goals label the recorded episodes; None: each task its own
    ghost: GhostMap | None = None  # observation -> MuJoCo qpos of the film's ghost (bench.report.ghost)
    paper_hz: float | None = None  # the paper's control frequency (RTX 3090), for the efficiency table
    # (plan, execute) of the paper's efficiency section where it differs from `horizons`
    paper_efficiency_horizons: tuple[int, int] | None = None
    heldout_dataset: str | None = None  # a held-out set of the same env, for bench.diagnostics.gates


__all__ = ["EnvFamily", "Horizons", "PROTOCOL_HORIZONS", "ProblemParts", "field_slice", "smooth_norm"]
