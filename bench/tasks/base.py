"""Core types of the task registry: state layouts, goal spaces, half-side splits and the `TaskSpec` itself.

A task is declarative: which env to build (and how to edit its model), how a test goal is drawn from an episode
seed and applied to the env, which data it trains on (and which episodes of it), which rule scores an episode,
and which observation entries mean what. What its env family shares with the family's other tasks (planning
problem, horizons, guidance scale, data spec, ...) is its `family` (`family.py`). `TaskSpec.make_env` turns it
into a gymnasium env (see `wrapper.py`).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from bench.tasks.family import EnvFamily
from bench.tasks.rules import SuccessRule, episode_step_infos, episode_step_observations
from bench.tasks.wrapper import GOAL_SEED_SALT, TaskEnv, goal_rng  # noqa: F401 (goal_rng, the salt: part of this API)

Goal = dict  # small dict of floats / numpy arrays; what planners see (also put in info['goal'])


# ----------------------------------------------------------------------------------------------------------------
# State layout
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StateLayout:
    """Names for slices of a flat observation vector of length `obs_dim`.

    `fields` is a tuple of (name, start, stop). `roles` says which named entries are the contact point, the object
    state and the goal-relevant quantity (what guidance functions need); each role maps to a tuple of field names.
    `obs_key` is set for dict observations (Shadow Hand: the layout describes `obs["observation"]`).
    """

    obs_dim: int
    fields: tuple[tuple[str, int, int], ...]
    roles: tuple[tuple[str, tuple[str, ...]], ...] = ()
    obs_key: str | None = None
    doc: tuple[tuple[str, str], ...] = ()  # (name, meaning) for the docs / --show

    def __post_init__(self):
        names = [f[0] for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate layout names in {names}")
        for name, start, stop in self.fields:
            if not (0 <= start < stop <= self.obs_dim):
                raise ValueError(f"layout slice {name}=[{start}:{stop}] is outside obs_dim {self.obs_dim}")
        for role, members in self.roles:
            for m in members:
                if m not in names:
                    raise ValueError(f"role {role!r} names unknown field {m!r}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f[0] for f in self.fields)

    def slice(self, name: str) -> slice:
        for n, start, stop in self.fields:
            if n == name:
                return slice(start, stop)
        raise KeyError(f"no layout field {name!r}; fields: {', '.join(self.names)}")

    def role(self, role: str) -> tuple[str, ...]:
        for r, members in self.roles:
            if r == role:
                return members
        raise KeyError(f"no role {role!r}; roles: {', '.join(r for r, _ in self.roles)}")

    def get(self, x: Any, name: str):
        """`x[..., slice]` for a numpy array or torch tensor of shape (..., obs_dim); keeps the last axis."""
        if isinstance(x, Mapping):
            if self.obs_key is None:
                raise TypeError("dict observation given to a flat-observation layout")
            x = x[self.obs_key]
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"last axis is {x.shape[-1]}, layout expects obs_dim {self.obs_dim}")
        return x[..., self.slice(name)]

    def select(self, x: Any, names: Sequence[str]):
        """Concatenation of several named slices along the last axis (numpy or torch)."""
        parts = [self.get(x, n) for n in names]
        if type(parts[0]).__module__.startswith("torch"):
            import torch

            return torch.cat(parts, dim=-1)
        return np.concatenate(parts, axis=-1)

    def table(self) -> list[tuple[str, str, str]]:
        """(name, index, meaning) rows."""
        meaning = dict(self.doc)
        rows = []
        for name, start, stop in self.fields:
            idx = f"{start}" if stop == start + 1 else f"{start}:{stop}"
            rows.append((name, idx, meaning.get(name, "")))
        return rows


# ----------------------------------------------------------------------------------------------------------------
# Goal spaces and splits
# ----------------------------------------------------------------------------------------------------------------
class GoalSpace(ABC):
    """How goals of one env family are drawn, encoded, applied to a freshly reset env, and read from data."""

    description: str = ""

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> Goal:
        """A goal from the full test-time distribution."""

    @abstractmethod
    def vector(self, goal: Goal) -> np.ndarray:
        """Flat float vector of the goal, for models."""

    @abstractmethod
    def apply(self, env, goal: Goal, obs, info):
        """Make the goal (and any start state it implies) true in `env` right after its reset; return the obs."""

    @abstractmethod
    def from_episode(self, episode) -> Goal:
        """The goal a recorded minari `EpisodeData` was pursuing."""

    def relabel(self, observations: np.ndarray, old_vector, new_vector) -> np.ndarray:
        """`observations` (..., obs_dim) of an episode recorded with goal vector `old_vector`, rewritten as if the
        goal had been `new_vector` (the entries that encode the goal; nothing physical changes). The default
        suits goal spaces whose goal is not in the observation (door angle, hammer depth): a copy."""
        return np.array(observations, copy=True)

    def rule_observations(self, states: np.ndarray):
        """What the task's rule reads, rebuilt from state rows (..., obs_dim) as the data holds them. The identity
        for flat-observation envs; a dict-observation env (the Shadow Hand) rebuilds the keys its rule needs."""
        return states


@dataclass(frozen=True)
class HalfSplit:
    """A half-side split: training episodes have `train_sign * value(goal) > 0`, test goals the opposite sign.

    Test goals are drawn by rejection sampling from the full goal distribution restricted to the test side, so
    their distribution is the full one conditioned on the side.
    """

    name: str
    quantity: str  # what `value` measures, in words (for docs and --show)
    value: Callable[[Goal], float]
    train_sign: int = +1
    train_side: str = "right"
    test_side: str = "left"
    max_tries: int = 10_000

    def __post_init__(self):
        if self.train_sign not in (-1, 1):
            raise ValueError("train_sign must be +1 or -1")

    def is_train(self, goal: Goal) -> bool:
        return self.train_sign * float(self.value(goal)) > 0

    def is_test(self, goal: Goal) -> bool:
        return self.train_sign * float(self.value(goal)) < 0

    def sample(self, space: GoalSpace, rng: np.random.Generator, side: str = "test") -> Goal:
        accept = self.is_test if side == "test" else self.is_train
        for _ in range(self.max_tries):
            g = space.sample(rng)
            if accept(g):
                return g
        raise RuntimeError(f"split {self.name}: no {side} goal in {self.max_tries} draws")


@dataclass(frozen=True)
class ModelEdit(ABC):
    """A change applied to the MuJoCo model right after `gym.make`."""

    @abstractmethod
    def apply(self, env) -> None: ...

    @abstractmethod
    def describe(self) -> str: ...


# ----------------------------------------------------------------------------------------------------------------
# The task
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskSpec:
    id: str
    description: str
    env_id: str
    max_episode_steps: int
    goal_space: GoalSpace
    rule: SuccessRule
    layout: StateLayout
    # The env family (its training data among others: `family.name` is the Adroit task, or "block", whose
    # dataset it trains on), and that dataset's id.
    family: EnvFamily
    dataset_id: str
    split: HalfSplit | None = None
    model_edits: tuple[ModelEdit, ...] = ()
    alt_rules: tuple[tuple[str, SuccessRule], ...] = ()
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    paper: str = ""  # what the paper says / its table entry

    @property
    def train_data(self) -> str:
        """The family whose dataset the task trains on (door, pen, hammer, relocate, block)."""
        return self.family.name

    # ---- goals ----
    def sample_goal(self, rng: np.random.Generator, side: str = "test") -> Goal:
        """A goal from one side of the split: "test" (the reported side; the full distribution for a task without
        a split) or "train" (the training data's side, for an in-distribution control of a half-side model)."""
        self.check_goal_side(side)
        if self.split is not None:
            return self.split.sample(self.goal_space, rng, side=side)
        return self.goal_space.sample(rng)

    def check_goal_side(self, side: str) -> None:
        if side not in ("test", "train"):
            raise ValueError(f"unknown goal side {side!r}; valid: test, train")
        if side == "train" and self.split is None:
            raise ValueError(f"task {self.id} has no half-side split, so its goals have no training side")

    def sample_goal_for_seed(self, seed: int, side: str = "test") -> Goal:
        return self.sample_goal(goal_rng(seed), side)

    def goal_vector(self, goal: Goal) -> np.ndarray:
        return np.asarray(self.goal_space.vector(goal), dtype=np.float64)

    # ---- data ----
    def goal_from_episode(self, episode) -> Goal:
        return self.goal_space.from_episode(episode)

    def episode_filter(self, episode) -> bool:
        """Whether a recorded episode of `train_data` belongs to this task's training set."""
        if self.split is None:
            return True
        return self.split.is_train(self.goal_from_episode(episode))

    # ---- scoring ----
    def get_rule(self, name: str | None = None) -> SuccessRule:
        if name is None or name == "default":
            return self.rule
        for n, r in self.alt_rules:
            if n == name:
                return r
        valid = ", ".join(["default", *[n for n, _ in self.alt_rules]])
        raise ValueError(f"task {self.id} has no rule {name!r}; valid: {valid}")

    def evaluate(self, observations, goal: Goal, infos: Mapping | None = None, rule: str | None = None) -> bool:
        """Success of a trajectory given as the post-step observations (T rows) and optional per-step infos."""
        return self.get_rule(rule).evaluate(observations, goal, infos)

    def score_episode(self, episode, goal: Goal | None = None, rule: str | None = None) -> bool:
        """Success of a recorded minari `EpisodeData` (observations with T+1 rows) under this task's rule."""
        goal = self.goal_from_episode(episode) if goal is None else goal
        obs = episode_step_observations(episode)
        return self.get_rule(rule).evaluate(obs, goal, episode_step_infos(episode))

    # ---- env ----
    def make_env(self, seed_goal: bool = True, rule: str | None = None, goal_side: str = "test", **kwargs):
        """The env with the model edits applied, wrapped to sample/apply goals (from `goal_side` of the split) and
        score episodes."""
        return TaskEnv(self, seed_goal=seed_goal, rule=rule, goal_side=goal_side, **kwargs)

    # ---- docs ----
    def describe(self) -> str:
        lines = [
            f"{self.id}: {self.description}",
            f"  env:            {self.env_id} (max_episode_steps={self.max_episode_steps})"
            + (f" kwargs={dict(self.env_kwargs)}" if self.env_kwargs else ""),
        ]
        for e in self.model_edits:
            lines.append(f"  model edit:     {e.describe()}")
        lines.append(f"  goal:           {self.goal_space.description}")
        lines.append(f"  training data:  {self.train_data} ({self.dataset_id})")
        if self.split is None:
            lines.append("  split:          none (all episodes train; test goals from the full distribution)")
        else:
            s = self.split
            sign = ">" if s.train_sign > 0 else "<"
            lines.append(
                f"  split:          {s.name}: train on {s.train_side} ({s.quantity} {sign} 0), "
                f"test on {s.test_side} (opposite sign, rejection-sampled)"
            )
        lines.append(f"  success rule:   {self.rule.describe()}")
        for n, r in self.alt_rules:
            lines.append(f"  alt rule {n!r}: {r.describe()}")
        if self.paper:
            lines.append(f"  paper:          {self.paper}")
        key = f" (of obs[{self.layout.obs_key!r}])" if self.layout.obs_key else ""
        lines.append(f"  state layout{key}, obs_dim={self.layout.obs_dim}:")
        for name, idx, meaning in self.layout.table():
            lines.append(f"    {name:<24} [{idx:>5}]  {meaning}")
        for role, members in self.layout.roles:
            lines.append(f"    role {role:<19} {', '.join(members)}")
        return "\n".join(lines)


def deg(x: float) -> float:
    return x * 180.0 / math.pi


__all__ = [
    "GOAL_SEED_SALT",
    "Goal",
    "GoalSpace",
    "HalfSplit",
    "ModelEdit",
    "StateLayout",
    "TaskSpec",
    "deg",
    "goal_rng",
]
