"""The evaluation protocol's settings: splits and their seeds, the per-task horizons (`horizons_for`; each env
family declares its own), the noise stream and `EvalConfig` (docs/protocol.md, sections 3-4). What runs the
episodes is `bench.evaluation.rollout`."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from bench.tasks.family import Horizons

EVAL_SEED_BASE = {"test": 1_000_000, "tune": 2_000_000, "train_side": 3_000_000}  # far from data seeds (seed i)
# The side of a half-side split each evaluation split draws its goals from. "train_side" is the in-distribution
# control: goals like the training data's, on starts no dataset episode used, so a half-side cell's failure can be
# told apart from a model that fails on its own training distribution too.
GOAL_SIDE = {"test": "test", "tune": "test", "train_side": "train"}
SEEDS_PER_TRY = 1000  # seed_index < SEEDS_PER_TRY
TIMING_SEED_OFFSET = 999  # the batch-1 timing episode of try t uses seed_index 999 (never a scored episode)


def horizons_for(task, train_horizon: int | None = None, plan_horizon: int | None = None,
                 replan_every: int | None = None) -> Horizons:
    """The task's horizons (its family's, `EnvFamily.horizons`), with explicit overrides, capped at the training
    horizon (and replan <= plan)."""
    base = task.family.horizons
    ph = int(plan_horizon or base.plan_horizon)
    if train_horizon is not None:
        ph = min(ph, int(train_horizon))
    re = int(replan_every or base.replan_every)
    if ph <= 0 or re <= 0:
        raise ValueError(f"plan horizon and replan period must be positive (got {ph}, {re})")
    return Horizons(ph, min(re, ph))


def noise_generator(seed: int) -> torch.Generator:
    """The sampling noise of a protocol batch: always a CPU generator, whatever device the planner runs on
    (diffusers draws on the CPU and moves the noise), so a CUDA cell and a CPU cell of the same seeds sample the
    same noise and differ only by kernel numerics, and a sweep worker and `bench.run` agree."""
    return torch.Generator(device="cpu").manual_seed(int(seed))


def episode_seed(try_idx: int, seed_idx: int, split: str = "test") -> int:
    if not 0 <= seed_idx < SEEDS_PER_TRY:
        raise ValueError(f"seed index must be in [0, {SEEDS_PER_TRY})")
    return EVAL_SEED_BASE[split] + SEEDS_PER_TRY * int(try_idx) + int(seed_idx)


def generator_seed(try_idx: int, n_seeds: int, split: str = "test") -> int:
    return episode_seed(try_idx, 0, split) * 1009 + int(n_seeds)


@dataclass
class EvalConfig:
    tries: int = 3
    seeds: int = 10
    sampler: str = "ddpm"
    steps: int | None = None
    plan_horizon: int = 8
    replan_every: int = 8
    max_episode_steps: int | None = None
    split: str = "test"  # "test": the reported goals; "tune": held-out goals for tuning (e.g. guidance scales);
    # "train_side": goals from the training side of a half-side split (an in-distribution control, never reported)
    device: str = "cpu"
    timing_episodes: int = 1
    rule: str | None = None
    progress: bool = True  # tqdm bar over the env steps of each batch (stderr)

    def __post_init__(self):
        for name in ("tries", "seeds", "plan_horizon", "replan_every"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive (got {getattr(self, name)})")
        if self.steps is not None and self.steps <= 0:
            raise ValueError(f"steps must be positive (got {self.steps})")
        if self.seeds > SEEDS_PER_TRY - 1:
            raise ValueError(f"at most {SEEDS_PER_TRY - 1} seeds per try")
        if self.split not in EVAL_SEED_BASE:
            raise ValueError(f"split must be one of {', '.join(EVAL_SEED_BASE)}")


__all__ = ["EVAL_SEED_BASE", "EvalConfig", "GOAL_SIDE", "Horizons", "SEEDS_PER_TRY",
           "TIMING_SEED_OFFSET", "episode_seed", "generator_seed", "horizons_for", "noise_generator"]
