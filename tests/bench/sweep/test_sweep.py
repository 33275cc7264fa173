"""bench.sweep / bench.sweep.store / bench.report: cells, shared models, crash-safe resume, executors, rendering."""
from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.sweep.executors import LocalExecutor
from bench.presets import get_preset
from bench.sweep.store import Store, cell_key
from bench.sweep import model_status_lines, order_jobs, plan_sweep, restrict, run_sweep
from bench.tables import Entry, TableSpec, get_table
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))
SMOKE = get_preset("smoke")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from data_collection import adroit

    root = tmp_path_factory.mktemp("sweep_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return root


def _table(methods=("diffuser", "dexhanddiff"), tasks=("door_open30", "door_open90")) -> TableSpec:
    entries = tuple(Entry(m, t, m, t, (50.0, 5.0)) for m in methods for t in tasks)
    return TableSpec("mini", "mini table", "success", entries, tuple(methods), tuple(tasks), average="col",
                     ours_row="dexhanddiff")


def _run(table, tmp, data_root, preset=SMOKE, executor=None):
    return run_sweep([table], preset, store=Store(tmp / "store"), executor=executor or LocalExecutor(1),
                     ckpt_dir=tmp / "ckpt", data_root=data_root, progress=False, log=lambda m: None)


def test_sweep_trains_each_model_once_and_resumes_without_redoing(data_root, tmp_path):
    preset = SMOKE.with_protocol(tries=2)
    table = _table()
    res = _run(table, tmp_path, data_root, preset)
    assert res["errors"] == [] and res["cells"] == 8 and res["done"] == 8 and res["done_before"] == 0
    assert res["models"] == 2 and res["trained"] == 2, "all door goals share one model per method"
    store = Store(tmp_path / "store")
    assert len(store.keys()) == 8 and store.corrupt() == []
    rec = store.get(store.keys()[0])
    assert len(rec["episodes"]) == 2 and all("seed" in e and "seed_index" in e for e in rec["episodes"])
    mtimes = {k: store.path(k).stat().st_mtime_ns for k in store.keys()}
    again = _run(table, tmp_path, data_root, preset)
    assert again["done_before"] == 8 and again["trained"] == 0
    status = model_status_lines(again["plan"], store, preset, tmp_path / "ckpt")
    assert len(status) == 2 and all(line.endswith("trained; 4/4 cells done") for line in status), status
    assert {k: store.path(k).stat().st_mtime_ns for k in store.keys()} == mtimes, "finished cells were redone"
    from bench.report import render_table

    render_table(table, preset, store, tmp_path / "out", again["plan"], n_boot=50)
    models = json.loads((tmp_path / "out" / "mini.provenance.json").read_text())["models"]
    assert len(models) == 2 and all(m["steps"] == preset.train.steps and m["train_compute_s"] > 0
                                    for m in models.values())
    # the checkpoints gone (another machine, the committed store): the model provenance is kept in the store
    import shutil

    shutil.rmtree(tmp_path / "ckpt")
    render_table(table, preset, store, tmp_path / "out2", again["plan"], n_boot=50)
    assert json.loads((tmp_path / "out2" / "mini.provenance.json").read_text())["models"] == models


def test_cell_equals_bench_run_for_the_same_try(data_root, tmp_path):
    table = _table(("dexhanddiff",), ("door_open30",))
    _run(table, tmp_path, data_root)
    store = Store(tmp_path / "store")
    (key,) = store.keys()
    cell = store.get(key)
    out = subprocess.run([sys.executable, "-m", "bench.run", "--method", "dexhanddiff", "--task", "door_open30",
                          "--preset", "smoke", "--data-root", str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"),
                          "--out", str(tmp_path / "runs"), "--json", "--threads", "1"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    rec = json.loads(out.stdout)
    assert rec["checkpoint"]["trained"] is False, "bench.run reused the sweep's model"
    fields = ("seed", "success", "steps", "return", "ghost_l2", "goal")
    assert [{f: e[f] for f in fields} for e in cell["episodes"]] == [{f: e[f] for f in fields}
                                                                      for e in rec["episodes"]]


def test_dry_run_status_names_what_each_model_still_needs(data_root, tmp_path):
    plan = plan_sweep([_table(methods=("diffuser",))], SMOKE, data_root=data_root)
    (mkey,) = plan.model_of
    store = Store(tmp_path / "store")
    (line,) = model_status_lines(plan, store, SMOKE, tmp_path / "ckpt")
    assert line == (f"  model {mkey} (diffuser): to train to step {SMOKE.train.steps}, not started; "
                    f"0/{len(plan.cells)} cells done")
    ckdir = tmp_path / "ckpt" / mkey / "checkpoints"
    (ckdir / "step_00000010").mkdir(parents=True)
    (ckdir / "LATEST").write_text("step_00000010\n")
    (line,) = model_status_lines(plan, store, SMOKE, tmp_path / "ckpt")
    assert "resumes from step_00000010" in line
    (ckdir / "LATEST").write_text("step_00000020\n")
    (line,) = model_status_lines(plan, store, SMOKE, tmp_path / "ckpt")
    assert "broken checkpoint" in line and "step_00000020" in line


def test_cell_keys_separate_denoiser_backends_that_change_results(data_root):
    keys = {}
    for backend in ("jit", "eager", "gemm", "inductor"):
        keys[backend] = [c.key for c in plan_sweep([_table(methods=("diffuser",))], SMOKE, data_root=data_root,
                                                   denoiser=backend).cells]
    assert keys["jit"] == [c.key for c in plan_sweep([_table(methods=("diffuser",))], SMOKE,
                                                     data_root=data_root).cells], "jit is the default"
    assert keys["jit"] == keys["eager"], "bitwise-equal backends share cells (and committed stores stay valid)"
    assert not set(keys["gemm"]) & set(keys["jit"]) and not set(keys["inductor"]) & set(keys["gemm"])


def test_ablation_variants_share_one_model(data_root):
    plan = plan_sweep([restrict(get_table("ablation"), tasks={"door_open30"})], SMOKE, data_root=data_root)
    by_method = {c.method: c.model_key for c in plan.cells}
    assert by_method["joint_sa"] == by_method["dyn_joint"] == by_method["dexhanddiff"]
    assert by_method["noguide"] == by_method["dyn_guide"] != by_method["dexhanddiff"]
    assert by_method["diffuser"] != by_method["dexhanddiff"]
    t1 = plan_sweep([restrict(get_table("table1"), tasks={"door_open30"})], SMOKE, data_root=data_root)
    m1 = {c.method: c.model_key for c in t1.cells}
    assert m1["dexhanddiff_disc"] != m1["dexhanddiff"], "-disc. trains with the goal inpainted"
    assert m1["diffuser_inpaint"] != m1["diffuser"]


def _sweep_cmd(tmp, data_root, out):
    return [sys.executable, "-m", "bench.sweep", "table1", "--preset", "smoke", "--methods", "diffuser,dexhanddiff",
            "--tasks", "door_open30,door_open70,door_open90", "--workers", "1", "--store", str(tmp / "store"),
            "--ckpt-dir", str(tmp / "ckpt"), "--data-root", str(data_root), "--out", str(out), "--quiet"]


def _table_numbers(csv: Path) -> pd.DataFrame:
    df = pd.read_csv(csv)
    return df[["row", "col", "status", "mean", "std", "n_episodes"]].sort_values(["row", "col"]).reset_index(drop=True)


def test_sigkill_at_random_points_then_resume_gives_the_same_table(data_root, tmp_path):
    t0 = time.perf_counter()
    ref = subprocess.run(_sweep_cmd(tmp_path / "ref", data_root, tmp_path / "ref_out"), capture_output=True,
                         text=True, timeout=600, cwd=REPO)
    ref_s = time.perf_counter() - t0
    assert ref.returncode == 0, ref.stderr
    rng = random.Random(0)
    kills = 0
    for attempt in range(12):  # kill points relative to the uninterrupted run's length, so a kill lands mid-run
        p = subprocess.Popen(_sweep_cmd(tmp_path / "k", data_root, tmp_path / "k_out"), cwd=REPO,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            p.wait(timeout=rng.uniform(0.2, 0.8) * ref_s)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.wait()
            kills += 1
            continue
        assert p.returncode == 0, p.stderr.read()
        break
    else:
        final = subprocess.run(_sweep_cmd(tmp_path / "k", data_root, tmp_path / "k_out"), capture_output=True,
                               text=True, timeout=600, cwd=REPO)
        assert final.returncode == 0, final.stderr
    assert kills >= 1, "the sweep was never interrupted"
    store = Store(tmp_path / "k" / "store")
    assert len(store.keys()) == 6 and store.corrupt() == [], "cells duplicated, missing or corrupt"
    pd.testing.assert_frame_equal(_table_numbers(tmp_path / "ref_out" / "table1.csv"),
                                  _table_numbers(tmp_path / "k_out" / "table1.csv"))


def test_render_matches_a_hand_made_store(data_root, tmp_path):
    """Three tries with 1/2, 2/2 and 0/2 successes -> 50.0 ± 40.8; a missing cell shows as not run."""
    from bench.report import render_table

    preset = SMOKE.with_protocol(tries=3)
    table = _table(("dexhanddiff", "diffuser"), ("door_open30",))
    plan = plan_sweep([table], preset, data_root=data_root)
    store = Store(tmp_path / "store")
    wins = {0: [True, False], 1: [True, True], 2: [False, False]}
    for key in plan.entry_cells[("mini", "dexhanddiff", "door_open30")]:
        cell = next(c for c in plan.cells if c.key == key)
        store.put(key, {"try": cell.try_idx, "timing": {}, "episodes": [
            {"seed": 1000 * cell.try_idx + i, "success": w, "ghost_l2": 1.0} for i, w in enumerate(wins[cell.try_idx])]})
    paths = render_table(table, preset, store, tmp_path / "out", plan, n_boot=200)
    md = (tmp_path / "out" / "mini.md").read_text()
    assert "| dexhanddiff | 50.0 ± 40.8 |" in md
    assert "| diffuser | — |" in md and "| dexhanddiff (paper) | 50.0 ± 5.0 |" in md
    csv = pd.read_csv(tmp_path / "out" / "mini.csv").set_index("row")
    assert csv.loc["dexhanddiff", "status"] == "done" and csv.loc["diffuser", "status"] == "not run"
    assert csv.loc["dexhanddiff", "n_episodes"] == 6
    assert 0.0 <= csv.loc["dexhanddiff", "ci_low"] <= 50.0 <= csv.loc["dexhanddiff", "ci_high"] <= 100.0
    assert {p.suffix for p in paths} >= {".md", ".csv", ".png"}
    eps = pd.read_csv(tmp_path / "out" / "mini.episodes.csv")
    assert len(eps) == 6 and eps["success"].sum() == 3 and sorted(eps["try"].unique()) == [0, 1, 2]
    prov = json.loads((tmp_path / "out" / "mini.provenance.json").read_text())
    assert prov["cells"] == {"done": 1, "not run": 1} and prov["models"] == {}


def test_a_checkout_without_the_dataset_renders_the_stored_cells(data_root, tmp_path):
    """The committed store renders where the training data is absent: the dataset identity its cells name keys
    them (and the table says so); two versions of the dataset in the store are ambiguous, and none is skipped."""
    from bench.data import dataset_identity
    from bench.report import render_tables

    table = _table(("dexhanddiff",), ("door_open30", "door_open90"))
    ds_id, ds_hash = dataset_identity("door_open30", "auto", data_root)
    plan = plan_sweep([table], SMOKE, data_root=data_root)
    store = Store(tmp_path / "store")
    for c in plan.cells:
        store.put(c.key, {"try": c.try_idx, "timing": {}, "dataset": {"id": ds_id, "hash": ds_hash},
                          "episodes": [{"seed": i, "success": i == 0, "ghost_l2": 1.0} for i in range(2)]})
    empty = tmp_path / "no_data"
    empty.mkdir()
    assert plan_sweep([table], SMOKE, data_root=empty).cells == []
    blind = plan_sweep([table], SMOKE, data_root=empty, recorded_datasets=store.dataset_identities)
    assert [c.key for c in blind.cells] == [c.key for c in plan.cells] and blind.entry_cells == plan.entry_cells
    render_tables([table], SMOKE, store, tmp_path / "out", data_root=empty, n_boot=50)
    md = (tmp_path / "out" / "mini.md").read_text()
    assert "| dexhanddiff | 50.0 ± 0.0 | 50.0 ± 0.0 |" in md
    assert f"{ds_id} is not on this machine" in md and ds_hash in md

    other = store.get(store.keys()[0])
    store.put("f" * 24, {**other, "dataset": {"id": ds_id, "hash": "0" * 16}})
    two = plan_sweep([table], SMOKE, data_root=empty, recorded_datasets=store.dataset_identities)
    assert two.cells == [] and all("2 versions" in r for r in two.skipped.values())


def test_sweep_of_some_methods_renders_the_whole_table(data_root, tmp_path, monkeypatch):
    """`--methods diffuser` runs only diffuser cells but the table it writes keeps the other rows of the store."""
    from bench import tables as tables_mod
    from bench.sweep import main

    assert SMOKE.protocol.tries == 1
    table = _table(("dexhanddiff", "diffuser"), ("door_open30",))
    monkeypatch.setitem(tables_mod.TABLES, "mini", table)
    plan = plan_sweep([table], SMOKE, data_root=data_root)
    store = Store(tmp_path / "store")
    for c in plan.cells:  # both rows already done: the sweep has nothing to train or run
        store.put(c.key, {"try": c.try_idx, "timing": {}, "episodes": [
            {"seed": i, "success": c.method == "dexhanddiff", "ghost_l2": 1.0} for i in range(2)]})
    rc = main(["mini", "--preset", "smoke", "--methods", "diffuser", "--store", str(tmp_path / "store"),
               "--data-root", str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"),
               "--workers", "1", "--quiet"])
    assert rc == 0
    md = (tmp_path / "out" / "mini.md").read_text()
    assert "| dexhanddiff | 100.0 ± 0.0 |" in md and "| diffuser | 0.0 ± 0.0 |" in md


def test_store_ignores_corrupt_and_foreign_files(tmp_path):
    store = Store(tmp_path)
    k = cell_key({"a": 1})
    store.put(k, {"x": 1})
    assert store.get(k)["x"] == 1
    store.path(k).write_text("{not json")
    assert store.get(k) is None and store.corrupt() == [store.path(k)]
    other = cell_key({"a": 2})
    store.path(other).parent.mkdir(parents=True, exist_ok=True)
    store.path(other).write_text(json.dumps({"key": k}))  # a record under the wrong name
    assert store.get(other) is None


def test_second_sweep_on_a_locked_store_is_refused(data_root, tmp_path):
    from bench.sweep import SweepError, store_lock

    store = Store(tmp_path / "store")
    with store_lock(store):
        with pytest.raises(SweepError, match="another sweep"):
            _run(_table(("diffuser",), ("door_open30",)), tmp_path, data_root)


@pytest.mark.parametrize("args,expect", [
    (["nope"], "unknown table 'nope'; valid tables: table1"),
    (["table1", "--preset", "huge"], "unknown preset 'huge'"),
    (["table1", "--methods", "magic"], "unknown method 'magic'"),
    (["table1", "--executor", "slurm", "--tasks", "door_open30", "--methods", "diffuser"], "unknown executor"),
])
def test_sweep_user_errors_are_one_line(args, expect, tmp_path):
    p = subprocess.run([sys.executable, "-m", "bench.sweep", *args, "--store", str(tmp_path / "s")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and expect in lines[0], p.stderr


def test_ray_executor_runs_a_tiny_sweep(data_root, tmp_path, monkeypatch):
    """Without an address the executor starts its own instance, even where RAY_ADDRESS (here a dead one) or a stale
    /tmp/ray/ray_current_cluster from an earlier `ray start` names another."""
    pytest.importorskip("ray")
    from bench.sweep.executors import RayExecutor

    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    ex = RayExecutor(workers=1)
    try:
        res = _run(_table(("diffuser",), ("door_open30", "door_open90")), tmp_path, data_root, executor=ex)
    finally:
        ex.close()
    assert res["errors"] == [] and res["done"] == 2 and res["trained"] == 1


def test_unreachable_ray_address_is_a_clear_error():
    pytest.importorskip("ray")
    from bench.sweep.executors import ExecutorError, RayExecutor

    with pytest.raises(ExecutorError, match="cannot start or reach a Ray cluster at 127.0.0.1:1"):
        RayExecutor(address="127.0.0.1:1")


def test_door_curve_figure_from_a_parametric_sweep(data_root, tmp_path):
    from bench.report import render_table

    table = restrict(get_table("door_curve"), methods={"diffuser"}, tasks={"door_open@40", "door_open@80"})
    assert table.cols == ("40°", "80°")
    res = _run(table, tmp_path, data_root)
    assert res["done"] == 2 and res["trained"] == 1
    paths = render_table(table, SMOKE, Store(tmp_path / "store"), tmp_path / "out", res["plan"], n_boot=100)
    assert tmp_path / "out" / "door_curve_angles.png" in paths


def test_cell_keys_ignore_settings_that_change_no_number(data_root):
    """Logging, progress and speed options of the training config leave every cell key as it is; steps do not."""
    base = plan_sweep([_table(("diffuser",), ("door_open30",))], SMOKE, data_root=data_root)
    quiet = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, log_every=7, progress=True)
                                ).with_speed_options(adam_impl="fused")
    longer = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, steps=40))
    same = plan_sweep([_table(("diffuser",), ("door_open30",))], quiet, data_root=data_root)
    other = plan_sweep([_table(("diffuser",), ("door_open30",))], longer, data_root=data_root)
    assert [c.key for c in base.cells] == [c.key for c in same.cells]
    assert [c.key for c in base.cells] != [c.key for c in other.cells]


def test_one_worker_evaluates_each_model_right_after_training_it():
    train = [("train", {"model_key": m}) for m in ("a", "b")]
    evals = [("eval", {"model_key": m, "n": i}) for i, m in enumerate("bcab")]
    seq = [(kind, job["model_key"]) for kind, job in order_jobs(train, evals, workers=1)]
    assert seq == [("eval", "c"), ("train", "a"), ("eval", "a"), ("train", "b"), ("eval", "b"), ("eval", "b")]
    assert order_jobs(train, evals, workers=2) == train + evals


def test_sampling_fields_added_later_leave_keys_alone_at_their_legacy_value():
    """A sampling field added after cells were stored is not in the key while at the value that reproduces the old
    behaviour (DexHandDiffConfig.KEY_OMIT_AT, not the current default), so the store's finished cells stay valid
    and a changed default makes new keys; set to anything else, it is in the key."""
    from bench.problem import planning_problem
    from bench.sweep import sampling_settings
    from methods import registry
    from methods.dexhanddiff import DexHandDiffConfig

    problem = planning_problem("door_open30")
    legacy = dict(DexHandDiffConfig.KEY_OMIT_AT)
    base = sampling_settings(registry.method_config("dexhanddiff", problem, **legacy))
    assert not set(legacy) & set(base) and "guide_max_step" in base
    changed = {"guide_target": "mean", "guide_max_norm": 0.5, "action_projection_steps": 50,
               "factor_measure": "clean", "consistent_encodings": True}
    mean = sampling_settings(registry.method_config("dexhanddiff", problem, **{**legacy, **changed}))
    assert mean == {**base, **changed}


def test_cell_keys_follow_sampling_settings_but_models_do_not(data_root, monkeypatch):
    """A changed default guidance cap (a sampling-time setting) keeps the model and makes new cells, so stored
    results of the old setting are never reported as the new one's."""
    from methods import registry

    table = _table(("dexhanddiff",), ("door_open30",))
    base = plan_sweep([table], SMOKE, data_root=data_root)
    entry = registry.METHODS["dexhanddiff"]
    monkeypatch.setitem(registry.METHODS, "dexhanddiff",
                        dataclasses.replace(entry, config={**entry.config, "guide_max_step": 0.2}))
    capped = plan_sweep([table], SMOKE, data_root=data_root)
    assert [c.model_key for c in base.cells] == [c.model_key for c in capped.cells]
    assert not {c.key for c in base.cells} & {c.key for c in capped.cells}
    assert capped.cells[0].spec["sampling"]["guide_max_step"] == 0.2


def test_training_further_keeps_the_checkpoint_earlier_cells_came_from(data_root, tmp_path, capsys):
    import shutil

    from bench.evaluation.cell import TRAINED_MARKER, prepare
    from methods.checkpoint import CheckpointError

    longer = SMOKE.with_train_steps(2 * SMOKE.train.steps)
    kw = dict(data_root=data_root, ckpt_dir=tmp_path / "ckpt", train=False)
    short = prepare("diffuser", "door_open30", SMOKE, **kw)
    assert short.ensure_trained()["trained"]
    more = prepare("diffuser", "door_open30", longer, **kw)
    assert more.run_dir == short.run_dir, "the step count is not part of the model's identity"
    info = more.ensure_trained()
    assert info["trained"] and info["resumed_from"] == SMOKE.train.steps
    # keep_checkpoints is 1 in smoke: without the KEEP file the short run's checkpoint would be pruned
    again = prepare("diffuser", "door_open30", SMOKE, **kw)
    assert again.ensure_trained()["loaded_step"] == SMOKE.train.steps
    assert prepare("diffuser", "door_open30", longer, **kw).ensure_trained()["loaded_step"] == 2 * SMOKE.train.steps
    shutil.rmtree(short.run_dir / "checkpoints" / f"step_{SMOKE.train.steps:08d}")
    plan = plan_sweep([_table(methods=("diffuser",), tasks=("door_open30",))], SMOKE, data_root=data_root)
    (line,) = model_status_lines(plan, Store(tmp_path / "store"), SMOKE, tmp_path / "ckpt")
    assert "whose checkpoint is gone" in line
    gone = f"trained past step {SMOKE.train.steps}.*it has: {2 * SMOKE.train.steps}"
    with pytest.raises(CheckpointError, match=gone):
        prepare("diffuser", "door_open30", SMOKE, **kw).ensure_trained()
    assert json.loads((short.run_dir / TRAINED_MARKER).read_text())["step"] == 2 * SMOKE.train.steps
    (short.run_dir / TRAINED_MARKER).unlink()  # as if the longer run had been killed after its last checkpoint
    with pytest.raises(CheckpointError, match="checkpoint past step"):
        prepare("diffuser", "door_open30", SMOKE, **kw).ensure_trained()
    from bench.run import main as run_main

    rc = run_main(["--method", "diffuser", "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
                   "--ckpt-dir", str(tmp_path / "ckpt")])
    assert rc == 2 and "checkpoint past step" in capsys.readouterr().err


def test_table_provenance_names_the_module_not_its_path(monkeypatch):
    from bench.report import tables as report

    repo = Path(report.__file__).resolve().parents[2]
    for main in ("sweep/__main__.py", "run.py"):  # python -m on a package (its __main__) and on a module
        monkeypatch.setattr(sys, "argv", [str(repo / "bench" / main), "table1", "--tasks", "door_open30,door_close"])
        name = "bench.sweep" if main.startswith("sweep") else "bench.run"
        assert report._invocation() == f"python -m {name} table1 --tasks door_open30,door_close"
    monkeypatch.setattr(sys, "argv", ["/usr/bin/somewhere-else", "x y"])
    assert report._invocation() == "/usr/bin/somewhere-else 'x y'"


def test_evaluating_a_trained_model_reads_only_its_data_summary(data_root, tmp_path):
    import shutil

    import torch

    from bench.evaluation.cell import prepare
    from bench.data import DatasetSummary, state_scale
    from methods.base import EpisodeBatch

    kw = dict(data_root=data_root, ckpt_dir=tmp_path / "ckpt")
    cold = prepare("dexhanddiff", "door_open30", SMOKE, lazy_data=True, **kw)
    assert isinstance(cold.data, EpisodeBatch) and cold.train_info["trained"], "an untrained model needs the episodes"
    lazy = prepare("dexhanddiff", "door_open90", SMOKE, lazy_data=True, **kw)
    full = prepare("dexhanddiff", "door_open90", SMOKE, **kw)
    assert isinstance(lazy.data, DatasetSummary) and isinstance(full.data, EpisodeBatch)
    assert lazy.model_key == full.model_key == cold.model_key and not lazy.train_info["trained"]
    assert np.array_equal(state_scale(lazy.data), state_scale(full.data))
    a, b = lazy.planner.state_dict(), full.planner.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), "the loaded models differ"
    gone = prepare("dexhanddiff", "door_open30", SMOKE, lazy_data=True, train=False, **kw)
    shutil.rmtree(gone.run_dir)  # the model disappears between planning and training: the episodes are read then
    assert gone.ensure_trained()["trained"] and isinstance(gone.data, EpisodeBatch)


def test_one_job_a_cell_timing_tries_first_with_several_workers(data_root, tmp_path):
    """The driver stores a cell when its job returns, so every job is one cell (a killed job loses only its own)."""
    from bench.sweep import make_jobs

    preset = SMOKE.with_protocol(tries=3)
    plan = plan_sweep([_table(("diffuser",), ("door_open30", "door_open50", "door_open90"))], preset,
                      data_root=data_root)
    kw = dict(ckpt_dir=tmp_path / "ckpt", data_source="auto", data_root=data_root, device="cpu")
    _, one = make_jobs(plan, Store(tmp_path / "s"), preset, workers=1, **kw)
    assert all(len(job["cells"]) == 1 for _, job in one) and len(one) == 9
    assert all("store" not in job for _, job in one), "workers never see the store"
    _, two = make_jobs(plan, Store(tmp_path / "s"), preset, workers=2, **kw)
    assert all(len(job["cells"]) == 1 for _, job in two) and len(two) == 9
    assert [job["cells"][0]["try"] for _, job in two] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert sorted(c["key"] for _, j in two for c in j["cells"]) == sorted(c["key"] for _, j in one for c in j["cells"])


def test_speed_flags_reach_sweep_workers(data_root, tmp_path):
    """--unet-layout time_major --guide-backend eager: spawned workers train and plan with them (their checkpoints
    and cell records say so), and the cells and models keep the keys of a default run (speed options)."""
    cmd = [sys.executable, "-m", "bench.sweep", "table1", "--preset", "smoke", "--methods", "diffuser", "--tasks",
           "door_open30,door_open90", "--workers", "2", "--store", str(tmp_path / "store"), "--ckpt-dir",
           str(tmp_path / "ckpt"), "--data-root", str(data_root), "--out", str(tmp_path / "out"), "--quiet",
           "--no-render", "--unet-layout", "time_major", "--guide-backend", "eager"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr
    saved = [f.read_text() for f in (tmp_path / "ckpt").rglob("*.json")]
    assert any('"unet_layout": "time_major"' in text for text in saved)
    plan = plan_sweep([_table(("diffuser",), ("door_open30", "door_open90"))], SMOKE, data_root=data_root)
    assert SMOKE.train_speed().unet_layout == "channels_first"
    store = Store(tmp_path / "store")
    assert {c.key for c in plan.cells} <= set(store.keys())
    assert {store.get(k)["guide_backend"] for k in store.keys()} == {"eager"}


def test_restricted_table_recomputes_the_papers_average_over_the_rows_shown():
    full = get_table("table2")
    assert restrict(full, methods=["dexhanddiff"]).paper_average["DexHandDiff"] == 70.7  # all rows: as printed
    half = restrict(full, tasks=["pen_half", "hammer_half", "relocate_half", "block_half"])
    assert half.paper_average == {"Diffuser (inpaint)": 27.5, "Conditional DP": 42.5, "DexHandDiff": 54.2}
    assert "recomputed over the 4 rows shown" in half.note
    t1 = restrict(get_table("table1"), tasks=["door_open30"])  # table 1 averages each method over the goals
    assert t1.paper_average["DexHandDiff"] == t1.entry("DexHandDiff", t1.cols[0]).paper[0]


def test_a_corrupt_stored_cell_is_named_and_redone(data_root, tmp_path, capsys):
    """A cell file that does not parse was rendered as "not run" without a word: the table's notes and the report
    name it, and the sweep says it redoes it (and does)."""
    from bench.report import main as report_main
    from bench.sweep import main as sweep_main
    from bench.sweep.store import Store

    args = ["table1", "--preset", "smoke", "--methods", "diffuser", "--tasks", "door_open30", "--quiet",
            "--threads", "1", "--workers", "1", "--data-source", "dapg", "--data-root", str(data_root),
            "--ckpt-dir", str(tmp_path / "ckpt"), "--store", str(tmp_path / "store"), "--out", str(tmp_path / "out")]
    assert sweep_main(args) == 0
    store = Store(tmp_path / "store")
    (key,) = store.keys()
    store.path(key).write_text('{"key": "' + key + '", "episodes": [')
    capsys.readouterr()
    assert report_main(["table1", "--preset", "smoke", "--methods", "diffuser", "--tasks", "door_open30",
                        "--store", str(tmp_path / "store"), "--out", str(tmp_path / "out"), "--data-source", "dapg",
                        "--data-root", str(data_root)]) == 0
    assert str(store.path(key)) in capsys.readouterr().err
    assert str(store.path(key)) in (tmp_path / "out" / "table1.md").read_text()
    assert sweep_main(args) == 0
    assert "do not parse and are redone" in capsys.readouterr().err
    assert store.get(key) is not None
