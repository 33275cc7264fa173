"""bench.run end to end on block_half (smoke preset) with a tiny random-policy block dataset.

bench.data reads the block data only under the task's dataset id (`dexbench/block-rotate-z/tqc-expert-v0`) and
has no id override, so the smoke set is written under that id inside a tmp root, by the real collector with
`--policy random --keep-all`; its provenance (source "random", "SMOKE TESTS ONLY") and its Minari
algorithm_name say what it is. It never leaves the tmp folder.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from tests import REPO_ROOT

REPO = REPO_ROOT
DATASET_ID = "dexbench/block-rotate-z/tqc-expert-v0"

pytestmark = pytest.mark.slow


def _env(home):
    return {**os.environ, "DEXBENCH_HOME": str(home), "OMP_NUM_THREADS": "1", "DEXBENCH_OFFLINE": "1"}


@pytest.fixture(scope="module")
def block_root(tmp_path_factory):
    pytest.importorskip("sb3_contrib")
    root = tmp_path_factory.mktemp("block_smoke")
    p = subprocess.run([sys.executable, "-m", "data_collection.block", "collect", "--policy", "random",
                        "--keep-all", "--episodes", "6", "--out", str(root), "--dataset-id", DATASET_ID, "--quiet"],
                       cwd=REPO, env=_env(root / "home"), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "RANDOM-policy" in p.stderr
    return root


def test_bench_reads_the_smoke_set(block_root):
    from bench.data import training_episodes
    from data_collection import minari_io

    ds = minari_io.load_local(DATASET_ID, block_root)
    assert ds.storage.metadata["dexbench_provenance"]["source"] == "random"
    assert "SMOKE TEST ONLY" in ds.storage.metadata["algorithm_name"]
    data = training_episodes("block_half", root=block_root)
    assert 0 < len(data) < 6 and data.observations[0].shape == (101, 61) and data.actions[0].shape == (100, 20)
    assert data.dataset_id == DATASET_ID + "#block_goal_yaw"


@pytest.mark.parametrize("method", ["diffuser", "dexhanddiff", "cond_dp"])
def test_bench_run_block_half_smoke(block_root, tmp_path, method):
    pytest.importorskip("methods.registry")
    args = ["--method", method, "--task", "block_half", "--preset", "smoke", "--data-root", str(block_root),
            "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"), "--json"]
    p = subprocess.run([sys.executable, "-m", "bench.run", *args], cwd=REPO, env=_env(tmp_path / "home"),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout)
    assert rec["task"] == "block_half" and rec["dataset"]["id"] == DATASET_ID + "#block_goal_yaw"
    assert len(rec["episodes"]) == 2 and 0.0 <= rec["summary"]["success_mean"] <= 1.0
    assert rec["checkpoint"]["trained"] is True
