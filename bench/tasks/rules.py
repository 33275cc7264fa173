"""Composable success rules.

A rule is a per-step *predicate* (a dataclass whose fields are its named tolerances) combined with a *temporal
aggregator* (count steps the D4RL way, hold over the final window, final step, never). Both work on arrays:
a predicate maps observations of shape (T, obs_dim) -- or a dict of such arrays for goal-based envs -- plus the goal
and optional per-step infos to T booleans; a single observation (obs_dim,) gives a 0-d boolean. So the same rule
scores a live episode (the wrapper keeps the post-step observations) and a recorded one (observations[1:]).

Convention: the trajectory a rule sees is the T observations *after* each of the T actions (not the reset
observation), which is what `step` returns and what D4RL's per-step `success` flags refer to.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np


def _fmt_fields(obj, skip=()) -> str:
    parts = []
    for f in fields(obj):
        if f.name in skip:
            continue
        v = getattr(obj, f.name)
        if isinstance(v, float):
            v = f"{v:g}"
        parts.append(f"{f.name}={v}")
    return ", ".join(parts)


class Predicate(ABC):
    """Per-step condition. Subclasses are frozen dataclasses; their fields are the named tolerances."""

    @abstractmethod
    def __call__(self, obs: Any, goal: Mapping, infos: Mapping | None = None) -> np.ndarray: ...

    def describe(self) -> str:
        return f"{type(self).__name__}({_fmt_fields(self)})"


@dataclass(frozen=True)
class InfoFlag(Predicate):
    """The env's own per-step flag, read from recorded/live infos (e.g. Adroit `success`)."""

    key: str = "success"

    def __call__(self, obs, goal, infos=None):
        if infos is None or self.key not in infos:
            raise KeyError(f"rule needs infos[{self.key!r}], which this trajectory does not have")
        return np.asarray(infos[self.key]).astype(bool)


class SuccessRule(ABC):
    """An episode-level verdict over a trajectory of post-step observations."""

    name: str = ""

    @abstractmethod
    def step_met(self, obs, goal, infos=None) -> np.ndarray:
        """The per-step 'goal met' flag(s) this rule is built on."""

    @abstractmethod
    def evaluate(self, obs, goal, infos=None) -> bool:
        """Success of the whole trajectory (T post-step rows)."""

    @abstractmethod
    def describe(self) -> str: ...


def _flags(pred: Predicate, obs, goal, infos) -> np.ndarray:
    return np.atleast_1d(np.asarray(pred(obs, goal, infos), dtype=bool))


@dataclass(frozen=True)
class CountSteps(SuccessRule):
    """D4RL / hand_dapg `evaluate_success`: success iff *more than* `min_steps` steps satisfy the predicate."""

    predicate: Predicate
    min_steps: int = 25

    def step_met(self, obs, goal, infos=None):
        return np.asarray(self.predicate(obs, goal, infos), dtype=bool)

    def evaluate(self, obs, goal, infos=None) -> bool:
        return bool(int(_flags(self.predicate, obs, goal, infos).sum()) > self.min_steps)

    def describe(self) -> str:
        return f"more than min_steps={self.min_steps} steps with {self.predicate.describe()}"


@dataclass(frozen=True)
class HoldAtEnd(SuccessRule):
    """Success iff the predicate holds at each of the last `hold_steps` steps ("reached and held at the end")."""

    predicate: Predicate
    hold_steps: int = 10

    def step_met(self, obs, goal, infos=None):
        return np.asarray(self.predicate(obs, goal, infos), dtype=bool)

    def evaluate(self, obs, goal, infos=None) -> bool:
        f = _flags(self.predicate, obs, goal, infos)
        return bool(len(f) >= self.hold_steps and f[-self.hold_steps:].all())

    def describe(self) -> str:
        return f"{self.predicate.describe()} at each of the last hold_steps={self.hold_steps} steps"


@dataclass(frozen=True)
class AtFinalStep(SuccessRule):
    """Success iff the predicate holds at the final step."""

    predicate: Predicate

    def step_met(self, obs, goal, infos=None):
        return np.asarray(self.predicate(obs, goal, infos), dtype=bool)

    def evaluate(self, obs, goal, infos=None) -> bool:
        f = _flags(self.predicate, obs, goal, infos)
        return bool(len(f) > 0 and f[-1])

    def describe(self) -> str:
        return f"{self.predicate.describe()} at the final step"


@dataclass(frozen=True)
class AnyOfLast(SuccessRule):
    """Success iff the predicate holds at any of the last `window` steps."""

    predicate: Predicate
    window: int = 5

    def step_met(self, obs, goal, infos=None):
        return np.asarray(self.predicate(obs, goal, infos), dtype=bool)

    def evaluate(self, obs, goal, infos=None) -> bool:
        f = _flags(self.predicate, obs, goal, infos)
        return bool(len(f) > 0 and f[-self.window:].any())

    def describe(self) -> str:
        return f"{self.predicate.describe()} at any of the last window={self.window} steps"


@dataclass(frozen=True)
class Never(SuccessRule):
    """Success iff the predicate holds at no step (a constraint, e.g. never overshoot)."""

    predicate: Predicate

    def step_met(self, obs, goal, infos=None):
        return ~np.asarray(self.predicate(obs, goal, infos), dtype=bool)

    def evaluate(self, obs, goal, infos=None) -> bool:
        return bool(not _flags(self.predicate, obs, goal, infos).any())

    def describe(self) -> str:
        return f"never {self.predicate.describe()}"


@dataclass(frozen=True)
class AllOf(SuccessRule):
    """Conjunction of rules; the per-step flag is the conjunction of the parts' per-step flags."""

    rules: tuple[SuccessRule, ...]

    def step_met(self, obs, goal, infos=None):
        out = None
        for r in self.rules:
            f = np.asarray(r.step_met(obs, goal, infos), dtype=bool)
            out = f if out is None else (out & f)
        return out

    def evaluate(self, obs, goal, infos=None) -> bool:
        return all(r.evaluate(obs, goal, infos) for r in self.rules)

    def describe(self) -> str:
        return " AND ".join(f"[{r.describe()}]" for r in self.rules)


# ----------------------------------------------------------------------------------------------------------------
# Helpers for recorded minari episodes
# ----------------------------------------------------------------------------------------------------------------
def _n_steps(episode) -> int:
    return int(len(episode.actions))


def episode_step_observations(episode):
    """The T post-step observations of an `EpisodeData` (its observations have T+1 rows, the first from reset)."""
    T = _n_steps(episode)
    obs = episode.observations
    if isinstance(obs, Mapping):
        return {k: np.asarray(v)[len(v) - T:] for k, v in obs.items()}
    obs = np.asarray(obs)
    return obs[len(obs) - T:]


def _align(v, T):
    if isinstance(v, Mapping):
        return {k: _align(x, T) for k, x in v.items()}
    v = np.asarray(v)
    if v.ndim >= 1 and len(v) in (T, T + 1):
        return v[len(v) - T:]
    return v


def episode_step_infos(episode) -> dict:
    """Per-step infos aligned to the T post-step observations (T+1-row infos lose their reset row)."""
    infos = getattr(episode, "infos", None) or {}
    return _align(infos, _n_steps(episode))


def episode_state(episode) -> Mapping:
    """`infos['state']` of a recorded episode, with a clear error when the collector did not record it."""
    infos = getattr(episode, "infos", None) or {}
    if "state" not in infos:
        raise KeyError(
            "this episode has no infos['state'] (the MuJoCo state the dexbench collector records); "
            "re-collect it with state infos or pass the goal explicitly"
        )
    return infos["state"]


def stack_observations(rows: list):
    """Stack a list of observations (arrays or dicts of arrays) into (T, ...) arrays."""
    if not rows:
        raise ValueError("no observations")
    if isinstance(rows[0], Mapping):
        return {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    return np.stack([np.asarray(r) for r in rows])
