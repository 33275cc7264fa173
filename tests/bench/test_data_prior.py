"""Goal relabelling against MuJoCo, and the data prior on tiny regenerated expert sets."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from bench.diagnostics import data_prior as prior
from bench.tasks import get_task
from tests import REPO_ROOT

DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR", REPO_ROOT.parent / "shared/data/hand_dapg"))


def rollout(task, seed, goal, actions):
    env = task.make_env()
    try:
        obs, _ = env.reset(seed=seed, options={"goal": goal})
        rows = [obs]
        for a in actions:
            rows.append(env.step(a)[0])
        return np.asarray(rows)
    finally:
        env.close()


@pytest.mark.parametrize("task_id", ["pen_half", "relocate_half", "door_open30", "hammer_half"])
def test_relabel_matches_the_simulator(task_id):
    """The same start and actions under another goal give the relabelled observations (the goal moves no body)."""
    task = get_task(task_id)
    a_goal, b_goal = prior.test_goals(task, tries=1, seeds=2)
    if task.split is not None:  # one goal from each side, so the relabel crosses the split
        b_goal = task.split.sample(task.goal_space, np.random.default_rng(5), side="train")
    env = task.make_env()
    rng = np.random.default_rng(0)
    actions = rng.uniform(env.action_space.low, env.action_space.high, size=(15, env.action_space.shape[0]))
    env.close()
    obs_a = rollout(task, 11, a_goal, actions)
    obs_b = rollout(task, 11, b_goal, actions)
    relabelled = task.goal_space.relabel(obs_a, task.goal_vector(a_goal), task.goal_vector(b_goal))
    np.testing.assert_allclose(relabelled, obs_b, atol=1e-9)
    if task_id in ("pen_half", "relocate_half"):
        assert not np.allclose(obs_a, obs_b)  # the goal is in the observation, so the test can fail


def test_test_goals_are_on_the_test_side():
    task = get_task("pen_half")
    goals = prior.test_goals(task)
    assert len(goals) == 30
    assert all(task.split.is_test(g) for g in goals)
    control = prior.test_goals(task, split="train_side")  # the in-distribution control's goals
    assert len(control) == 30 and all(task.split.is_train(g) for g in control)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from data_collection import adroit

    root = tmp_path_factory.mktemp("prior_data")
    adroit.build_dapg("relocate", episodes=12, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=12,
                      progress=False)
    return root


def test_data_prior_of_a_half_split(root):
    """The expert meets its own goals; relabelled to the other side of the table it meets none of them."""
    from bench.data import training_episodes

    full = get_task("relocate_full")
    data = training_episodes(full, source="dapg", root=root)
    own = [full.evaluate(np.asarray(o)[1:], {"target_pos": g}) for o, g in zip(data.observations, data.goals)]
    assert np.mean(own) >= 0.75  # the DAPG expert relocates (FACTS.md: ~0.9+)

    half = prior.data_prior("relocate_half", source="dapg", root=root, tries=1)
    assert half["goals"] == 10 and 0 < half["train_episodes"] < 12
    assert half["random_demo"] <= 0.1 and 0.0 <= half["best_demo"] <= 1.0
    same = prior.score_matrix(full, data.observations, data.goals, [{"target_pos": g} for g in data.goals[:3]])
    assert same[np.arange(3), np.arange(3)].tolist() == [bool(x) for x in own[:3]]


def test_block_relabel_and_rule_view_match_the_simulator():
    """The block's goal moves no body and is not in the flat observation; the rule's view rebuilt from the flat rows
    is the env's achieved_goal, and scores a relabelled episode like the env's own rule."""
    from gymnasium_robotics.utils import rotations

    from bench.tasks.block import yaw_quat

    task = get_task("block_half")
    test_goal = prior.test_goals(task, tries=1, seeds=1)[0]
    train_goal = task.split.sample(task.goal_space, np.random.default_rng(5), side="train")
    env = task.make_env()
    actions = np.random.default_rng(0).uniform(env.action_space.low, env.action_space.high,
                                               size=(15, env.action_space.shape[0]))
    env.close()
    runs = []
    for goal in (test_goal, train_goal):
        env = task.make_env()
        try:
            rows = [env.reset(seed=11, options={"goal": goal})[0]]
            rows += [env.step(a)[0] for a in actions]
        finally:
            env.close()
        runs.append({k: np.asarray([r[k] for r in rows]) for k in ("observation", "achieved_goal", "desired_goal")})
    a, b = runs
    assert not np.allclose(a["desired_goal"], b["desired_goal"])  # the goals differ, so the test can fail
    relabelled = task.goal_space.relabel(a["observation"], task.goal_vector(test_goal), task.goal_vector(train_goal))
    np.testing.assert_allclose(relabelled, b["observation"], atol=1e-9)
    view = task.goal_space.rule_observations(relabelled)
    np.testing.assert_allclose(view["achieved_goal"], b["achieved_goal"], atol=1e-9)
    final_quat = b["achieved_goal"][-1, 3:7]
    assert task.evaluate(view, {"quat": final_quat})
    flipped = {"quat": rotations.quat_mul(final_quat, yaw_quat(np.pi))}  # a rotation error of pi
    assert not task.evaluate(view, flipped)
    ok = prior.score_matrix(task, [a["observation"]], [task.goal_vector(test_goal)], [{"quat": final_quat}, flipped])
    assert ok[:, 0].tolist() == [True, False]
