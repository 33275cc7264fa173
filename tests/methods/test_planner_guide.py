"""docs/planners.md's example planner (methods/bc.py): one file + one registry line, run by the harness as a user
would (`bench.run`, and `bench.sweep TABLE --methods bc` adding a row no table module lists)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.presets import get_preset
from bench.sweep.store import Store
from bench.sweep import restrict, run_sweep
from bench.tables import NOT_IN_PAPER, get_table
from methods import accel
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))
pytestmark = pytest.mark.skipif(not (Path(DAPG_DIR) / "policies").is_dir(), reason=f"hand_dapg files not at {DAPG_DIR}")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from data_collection import adroit

    root = tmp_path_factory.mktemp("bc_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return root


def test_bc_is_a_planner_without_a_denoiser(data_root):
    from bench.data import training_episodes
    from bench.problem import planning_problem
    from bench.tasks import get_task
    from methods import registry
    from methods.training import TrainConfig

    task = get_task("door_open90")
    problem = planning_problem(task)
    planner = registry.build_planner("bc", problem, defaults=get_preset("paper").planner, hidden=32, layers=2)
    assert planner.config.horizon == 32 and not hasattr(planner.config, "dim")  # only the fields it has
    data = training_episodes(task, source="dapg", root=data_root)
    planner.fit(data, TrainConfig(steps=30, batch_size=16, log_every=10, checkpoint_every=30, progress=False),
                data_root / "run", meta=_meta(planner, data))
    obs = torch.as_tensor(np.stack([o[0] for o in data.observations]))
    goal = torch.as_tensor(np.stack(data.goals))
    plan = planner.plan(obs, goal, horizon=8)
    assert plan.actions.shape == (len(data), 8, problem.action_dim) and plan.states is None
    assert torch.isfinite(plan.actions).all()
    assert accel.backends(accel.accelerate(planner)) == {"denoiser": None, "guide": "graph"}
    with pytest.raises(ValueError, match="no denoiser"):
        accel.accelerate(planner, denoiser="gemm")
    planner.reset()
    with pytest.raises(ValueError, match="takes no guide file"):
        planner.set_guide("guide.py")


def _meta(planner, data):
    from methods.planner import checkpoint_meta

    return checkpoint_meta(type(planner), planner.config, data.dataset_id, data.dataset_hash, None)


def test_bench_run_evaluates_bc(data_root, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "bench.run", "--method", "bc", "--task", "door_open90", "--preset", "smoke",
         "--data-source", "dapg", "--data-root", str(data_root), "--out", str(tmp_path / "runs")],
        cwd=REPO, capture_output=True, text=True, env={**os.environ, "DEXBENCH_HOME": str(tmp_path / "home")},
        timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    (path,) = (tmp_path / "runs").glob("*.json")
    rec = json.loads(path.read_text())
    assert rec["method"] == "bc" and len(rec["episodes"]) == 2


def test_sweep_methods_adds_a_row_for_a_method_no_table_lists(data_root, tmp_path):
    table = restrict(get_table("table1"), ["bc"], ["door_open30", "door_open90"])
    assert table.rows == (f"bc {NOT_IN_PAPER}",) and table.cols == ("Open 30°", "Open 90°")
    assert {(e.method, e.task, e.paper) for e in table.entries} == {("bc", "door_open30", None),
                                                                    ("bc", "door_open90", None)}
    wide = restrict(get_table("table2"), ["bc", "dexhanddiff"], ["door_open90"])
    assert wide.cols == ("DexHandDiff", f"bc {NOT_IN_PAPER}")  # table 2's methods are its columns

    res = run_sweep([table], get_preset("smoke"), store=Store(tmp_path / "store"), executor=_local(),
                    ckpt_dir=tmp_path / "ckpt", data_source="dapg", data_root=data_root, progress=False,
                    log=lambda m: None)
    assert res["errors"] == [] and res["done"] == 2 and res["trained"] == 1


def _local():
    from bench.sweep.executors import LocalExecutor

    return LocalExecutor(1)


def test_the_table_the_sweep_writes_has_the_new_methods_row(data_root, tmp_path):
    """What the CLI writes, not only the spec: `--methods bc,diffusion_policy` puts a bc row into table1.md/.csv
    beside diffusion_policy's (it was missing), and a later sweep of the table's own methods keeps it."""
    from bench.sweep import main as sweep_main

    base = ["table1", "--preset", "smoke", "--tasks", "door_open30", "--quiet", "--threads", "1", "--workers", "1",
            "--data-source", "dapg", "--data-root", str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"),
            "--store", str(tmp_path / "store"), "--out", str(tmp_path / "out")]
    assert sweep_main([*base, "--methods", "bc,diffusion_policy"]) == 0
    for name in ("table1.md", "table1.csv"):
        text = (tmp_path / "out" / name).read_text()
        assert f"bc {NOT_IN_PAPER}" in text and "Diffusion Policy" in text, text
    assert sweep_main([*base, "--methods", "diffusion_policy"]) == 0  # bc is not asked for: its stored row stays
    assert f"bc {NOT_IN_PAPER}" in (tmp_path / "out" / "table1.md").read_text()
