"""bench.evaluation: batched receding-horizon mechanics (stub planner) and real registry planners (smoke)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from bench.evaluation import EvalConfig, episode_seed, evaluate, horizons_for
from bench.problem import planning_problem
from bench.tasks import get_task
from methods.base import Plan
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()
TIMING_KEYS = {"plan_ms", "plan_ms_mean"}


class StubPlanner(nn.Module):
    """Random actions from the generator; `states` = the current state held (or None)."""

    def __init__(self, action_dim, with_states=True):
        super().__init__()
        self.action_dim, self.with_states = action_dim, with_states
        self.calls = []

    def reset(self):  # the evaluation calls it before every episode (methods.planner.Planner.reset)
        pass

    def plan(self, obs, goal, *, history=None, sampler="ddpm", steps=None, generator=None, horizon=None):
        self.calls.append({"B": obs.shape[0], "horizon": horizon, "history": tuple(history.shape),
                           "obs_is_last_history": bool(torch.equal(history[:, -1], obs)), "goal": goal.shape})
        a = 0.3 * torch.randn(obs.shape[0], horizon, self.action_dim, generator=generator)
        states = obs[:, None].expand(-1, horizon, -1).clone() if self.with_states else None
        return Plan(actions=a, states=states)


def _strip(records):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def test_batched_lockstep_mechanics():
    task = get_task("door_open30")
    cfg = EvalConfig(tries=2, seeds=3, plan_horizon=8, replan_every=5, max_episode_steps=12, timing_episodes=1)
    pl = StubPlanner(28)
    res = evaluate(pl, task, cfg, scale=np.ones(39), method_id="stub")
    assert len(res.records) == 6 and res.summary["episodes"] == 6
    # 12 steps, 5 per plan -> 3 plan calls per try, each ONE call for the whole batch of 3
    scored_calls = [c for c in pl.calls if c["B"] == 3]
    assert len(scored_calls) == 2 * 3 and all(c["horizon"] == 8 for c in scored_calls)
    assert all(c["obs_is_last_history"] for c in pl.calls)
    assert [c["history"][1] for c in scored_calls[:3]] == [1, 6, 11]
    for t in range(2):
        rs = [r for r in res.records if r["try"] == t]
        assert [r["seed"] for r in rs] == [episode_seed(t, i) for i in range(3)]
        assert [r["seed_index"] for r in rs] == [0, 1, 2]
    for r in res.records:
        assert r["steps"] == 12 and r["plan_count"] == 3 and len(r["plan_ms"]) == 3
        assert r["task"] == "door_open30" and r["method"] == "stub" and isinstance(r["success"], bool)
        assert r["ghost_l2"] is not None and r["ghost_l2"] > 0
        assert len(r["final_goal_quantity"]) == 1 and 0.0 <= r["final_goal_quantity"][0] < 1.6  # hinge, rad
        assert 0.0 < r["min_contact_distance"] < 1.0  # palm to handle, m
        # one goal_trace row per plan call; the stub's plan holds the current state, so it promises "now"
        assert [row[0] for row in r["goal_trace"]] == [0, 5, 10]
        assert all(row[1] == row[2] == row[3] for row in r["goal_trace"])
    assert res.summary["success_std"] == pytest.approx(np.std(res.summary["success_per_try"]))
    assert res.summary["control_hz"] > 0 and res.timing["episodes"][0]["steps"] == 12
    # goals differ per seed for a task with random goals, and are recorded
    again = evaluate(StubPlanner(28), task, cfg, scale=np.ones(39), method_id="stub")
    assert _strip(again.records) == _strip(res.records), "same seeds -> identical records"


def test_ghost_absent_without_states_and_zero_for_a_perfect_predictor():
    task = get_task("door_open30")
    cfg = EvalConfig(tries=1, seeds=2, plan_horizon=4, replan_every=4, max_episode_steps=8, timing_episodes=0)
    res = evaluate(StubPlanner(28, with_states=False), task, cfg, method_id="stub")
    assert all(r["ghost_l2"] is None and r["goal_trace"] is None for r in res.records)
    assert res.summary["ghost_l2"] is None
    assert res.summary["control_hz"] is None


def test_relocate_goals_on_the_test_side():
    task = get_task("relocate_half")
    cfg = EvalConfig(tries=1, seeds=3, plan_horizon=4, replan_every=4, max_episode_steps=4, timing_episodes=0)
    res = evaluate(StubPlanner(30), task, cfg, method_id="stub")
    assert all(r["goal"][0] < 0 for r in res.records), "half-side relocation tests on the left half"


def test_train_side_split_draws_training_goals_on_fresh_seeds():
    task = get_task("relocate_half")
    cfg = EvalConfig(tries=1, seeds=3, plan_horizon=4, replan_every=4, max_episode_steps=4, timing_episodes=0,
                     split="train_side")
    res = evaluate(StubPlanner(30), task, cfg, method_id="stub")
    assert all(r["goal"][0] > 0 for r in res.records), "the in-distribution control draws right-half targets"
    assert {r["seed"] for r in res.records} == {3_000_000, 3_000_001, 3_000_002}  # no dataset or test seed
    with pytest.raises(ValueError, match="has no half-side split"):
        evaluate(StubPlanner(30), get_task("relocate_full"), cfg, method_id="stub")
    with pytest.raises(ValueError, match="unknown goal side"):
        task.make_env(goal_side="left")


def test_run_cli_splits_match_the_protocol():
    from bench.evaluation import EVAL_SEED_BASE, GOAL_SIDE
    from bench.run import SPLITS

    assert SPLITS == tuple(EVAL_SEED_BASE) == tuple(GOAL_SIDE)


# ---------------------------------------------------------------------------------------------------------------
# real planners from the registry (smoke preset), trained on a tiny DAPG door set
# ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def door_data(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from bench.data import training_episodes
    from data_collection import adroit

    root = tmp_path_factory.mktemp("bench_eval_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return training_episodes("door_open30", root=root)


def _trained(method_id, data):
    registry = pytest.importorskip("methods.registry")
    from bench.presets import get_preset
    from methods.checkpoint import CheckpointMeta

    preset = get_preset("smoke")
    problem = planning_problem("door_open30", max_episode_steps=16)
    torch.manual_seed(0)
    try:
        pl = registry.build_planner(method_id, problem, **preset.planner)
    except ImportError as e:
        pytest.skip(f"{method_id} not available yet: {e}")
    meta = CheckpointMeta(method_id, pl.config, data.dataset_id, data.dataset_hash, preset.key())
    pl.fit(data, preset.train, tempfile.mkdtemp(prefix="bench_eval_"), meta)
    return pl


@pytest.mark.parametrize("method_id,has_states", [("diffuser", True), ("diffusion_policy", False),
                                                  ("decision_diffuser", True), ("dexhanddiff", True)])
def test_registry_planner_on_door(door_data, method_id, has_states):
    from bench.data import state_scale

    pl = _trained(method_id, door_data)
    task = get_task("door_open30")
    hz = horizons_for(task, train_horizon=pl.config.horizon)
    cfg = EvalConfig(tries=1, seeds=2, plan_horizon=hz.plan_horizon, replan_every=hz.replan_every,
                     max_episode_steps=16, timing_episodes=0)
    calls = []
    orig = pl.plan

    def counting(*a, **k):
        calls.append(a[0].shape[0])
        return orig(*a, **k)

    pl.plan = counting
    res = evaluate(pl, task, cfg, scale=state_scale(door_data), method_id=method_id)
    assert len(res.records) == 2 and all(r["steps"] == 16 for r in res.records)
    assert calls == [2] * res.records[0]["plan_count"] and len(calls) >= 16 // hz.replan_every
    assert all((r["ghost_l2"] is not None) == has_states for r in res.records)
    again = evaluate(pl, task, cfg, scale=state_scale(door_data), method_id=method_id)
    assert _strip(again.records) == _strip(res.records)
