"""A task of one's own, one file outside bench/ (tests/bench/tasks/toy_door.py, named in DEXBENCH_TASK_MODULES), runs
end to end as a user would: `bench.run --task` writes its record, and `bench.sweep TABLE --tasks door_open30,<it>`
writes a table with a column for it, though no table module lists it (`bench.tables.with_tasks`)."""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cells import restrict
from bench.tables import NOT_IN_PAPER, get_table, unlisted_tasks, with_tasks
from bench.tasks import UnknownTaskError
from tests import REPO_ROOT
from tests.bench.test_run import data_root  # noqa: F401 - the 4-episode door set fixture

TOY_DIR = Path(__file__).parent
TOY_ID, TOY_COL = "toy_door45", f"toy_door45 {NOT_IN_PAPER}"


def _env(home):
    return {**os.environ, "DEXBENCH_HOME": str(home), "OMP_NUM_THREADS": "1", "DEXBENCH_OFFLINE": "1",
            "DEXBENCH_TASK_MODULES": "toy_door",
            "PYTHONPATH": os.pathsep.join([str(TOY_DIR), str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}


def _cli(module, args, home, timeout=600):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO_ROOT, env=_env(home), capture_output=True,
                          text=True, timeout=timeout)


# ----- the table spec -------------------------------------------------------------------------------------------
def test_with_tasks_adds_a_column_for_a_task_no_table_lists():
    t1 = get_table("table1")
    assert with_tasks(t1, ["door_open30", "door_close"]) is t1  # tasks it lists: the table as it is
    wide = with_tasks(t1, ["door_open@45"])
    assert wide.rows == t1.rows and wide.cols == (*t1.cols, f"door_open@45 {NOT_IN_PAPER}")
    new = [e for e in wide.entries if e.task == "door_open@45"]
    assert [e.method for e in new] == [e.method for e in t1.entries if e.task == "door_open30"]
    assert all(e.paper is None and e.guide is None and e.eval == () for e in new)
    shown = restrict(wide, None, ["door_open30", "door_open@45"])
    assert shown.cols == ("Open 30°", f"door_open@45 {NOT_IN_PAPER}") and len(shown.entries) == 2 * len(t1.rows)
    assert "recomputed over the 2 columns shown (its printed one covers all 6)" in shown.note  # the paper's 6

    t2 = with_tasks(get_table("table2"), ["door_open@45"])  # columns are methods: the task is a row
    assert t2.rows[-1] == f"door_open@45 {NOT_IN_PAPER}" and t2.cols == get_table("table2").cols
    t4 = with_tasks(get_table("table4"), ["door_open@45"])  # a guide file named for its task: the new task's
    guides = [e.guide for e in t4.entries if e.task == "door_open@45"]
    assert guides == [None, None, "results/llm_guides/door_open@45.py"]

    assert unlisted_tasks([t1, get_table("table2")], ["pen_full", "door_open@45", "door_open30"]) == ["door_open@45"]
    with pytest.raises(UnknownTaskError, match="unknown task 'no_such_task'; valid ids: door_open30"):
        with_tasks(t1, ["no_such_task"])


def test_an_unknown_task_is_still_one_clear_line(tmp_path, capsys):
    from bench.report.tables import main as report_main
    from bench.sweep import main as sweep_main

    base = ["--preset", "smoke", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "out")]
    assert sweep_main(["table1", "--tasks", "door_open30,no_such_task", *base]) == 2
    assert report_main(["table1", "--tasks", "door_open30,no_such_task", *base]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(l.startswith("error: unknown task 'no_such_task'; valid ids: door_open30")
                                 for l in err), err


# ----- end to end -----------------------------------------------------------------------------------------------
def test_a_one_file_task_runs_in_bench_run_and_bench_sweep(data_root, tmp_path):
    home, ckpt = tmp_path / "home", tmp_path / "ckpt"
    run = _cli("bench.run", ["--method", "diffusion_policy", "--task", TOY_ID, "--preset", "smoke", "--data-root",
                             str(data_root), "--ckpt-dir", str(ckpt), "--out", str(tmp_path / "runs"), "--json"], home)
    assert run.returncode == 0, run.stderr
    rec = json.loads(run.stdout)
    assert rec["task"] == TOY_ID and rec["method"] == "diffusion_policy" and len(rec["episodes"]) == 2
    assert rec["summary"]["episodes"] == 2 and 0 <= rec["summary"]["success_mean"] <= 100
    assert all(e["task"] == TOY_ID and e["goal"] == pytest.approx([math.radians(45)]) for e in rec["episodes"])
    assert [json.loads(f.read_text())["task"] for f in (tmp_path / "runs").glob("*.json")] == [TOY_ID]

    out = tmp_path / "tables"
    sweep = _cli("bench.sweep", ["table1", "--methods", "diffusion_policy", "--tasks", f"door_open30,{TOY_ID}",
                                 "--preset", "smoke", "--quiet", "--threads", "1", "--workers", "1",
                                 "--data-source", "dapg", "--data-root", str(data_root), "--ckpt-dir", str(ckpt),
                                 "--store", str(tmp_path / "store"), "--out", str(out)], home)
    assert sweep.returncode == 0, sweep.stderr + sweep.stdout
    assert "2/2 cells done" in sweep.stdout and "0 models trained" in sweep.stdout, sweep.stdout  # bench.run's
    md = (out / "table1.md").read_text()
    assert TOY_COL in md and "Open 30°" in md, md
    assert "| Diffusion Policy | " in md and md.count(TOY_COL) == 2, md  # the table and its intervals
    dp = next(line for line in md.splitlines() if line.startswith("| Diffusion Policy | "))
    assert "—" not in dp, dp  # both cells done (— marks a cell not run)
    cells = {(r["method"], r["task"]): r for r in csv.DictReader((out / "table1.csv").open())}
    toy = cells[("diffusion_policy", TOY_ID)]
    assert toy["col"] == TOY_COL and toy["status"] == "done" and toy["mean"] != "" and toy["paper_mean"] == ""
    assert cells[("diffusion_policy", "door_open30")]["status"] == "done"
    assert cells[("dexhanddiff", TOY_ID)]["status"] == "not run"  # the table's other rows get the column too

    report = _cli("bench.report", ["table1", "--tasks", f"door_open30,{TOY_ID}", "--preset", "smoke", "--data-source",
                                   "dapg", "--data-root", str(data_root), "--store", str(tmp_path / "store"),
                                   "--out", str(tmp_path / "report")], home)
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "report" / "table1.md").read_text() == md  # the report renders the same table from the store
