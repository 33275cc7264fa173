"""The DAPG experts, run through the task wrappers, meet the rules of the tasks they were trained for.

This ties the success rules to real behaviour: a rule that fails the expert on its own training task would make
every planner's number on that task meaningless.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from bench.tasks import get_task
from data_collection import dapg
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()
pytestmark = pytest.mark.skipif(not (DAPG_DIR / "policies").is_dir(), reason=f"no hand_dapg files at {DAPG_DIR}")


def _expert_success(task_id: str, policy_task: str, seeds) -> list[bool]:
    task = get_task(task_id)
    policy = dapg.load_policy(policy_task, dapg_dir=DAPG_DIR, allow_download=False)
    env = task.make_env()
    out = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        assert "goal" in info
        done = False
        while not done:
            action = np.clip(policy.mean_action(obs), -1.0, 1.0)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        assert "task_success" in info
        assert info["task_success"] == env.episode_success()
        out.append(bool(info["task_success"]))
    env.close()
    return out


@pytest.mark.parametrize(
    "task_id, policy_task",
    [("door_open90", "door"), ("hammer_full", "hammer"), ("relocate_full", "relocate")],
)
def test_expert_meets_its_training_task_rule(task_id, policy_task):
    assert all(_expert_success(task_id, policy_task, seeds=range(3)))


def test_full_drive_expert_fails_the_half_drive_rule():
    # hammer_half is a goal the training data never shows: driving the nail fully must not count as half drive.
    assert not any(_expert_success("hammer_half", "hammer", seeds=range(2)))


def test_open90_expert_fails_the_30_degree_goal():
    assert not any(_expert_success("door_open30", "door", seeds=range(2)))
