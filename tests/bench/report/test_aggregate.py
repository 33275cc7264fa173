"""bench.report.aggregate (IQM, performance profile) and bench.report.cross_task on known answers."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bench.report import aggregate, stats
from bench.report.cross_task import add_iqm, profile_figure
from bench.report.figures import profile_chart
from bench.tables import Entry, TableSpec
from tests.bench.report.test_stats import ALL, NONE, episodes, frame, rate

N_BOOT = 300


# -------------------------------------------------------------------------------------------------------------- iqm
def test_iqm_of_known_arrays():
    assert aggregate.iqm(np.arange(8)) == 3.5  # 0 1 | 2 3 4 5 | 6 7
    assert aggregate.iqm([5, 0, 0, 0]) == 0.0  # one cut from each end: the 0 and the 5
    assert aggregate.iqm([1, 2, 3]) == 2.0  # int(3 / 4) = 0: nothing cut, the mean
    assert aggregate.iqm([[0, 1, 2, 100], [3, 4, 5, 6]]) == 3.5  # flattened: 0 1 | 2 3 4 5 | 6 100
    assert np.allclose(aggregate.iqm([[0, 1, 2, 100], [3, 4, 5, 6]], axis=1), [1.5, 4.5])
    assert np.isnan(aggregate.iqm([]))


def test_iqm_ignores_an_outlying_quarter_where_the_mean_does_not():
    scores = [0.5] * 9 + [1.0] * 3  # 12 runs: 3 cut from each end, the three 1.0s among them
    assert aggregate.iqm(scores) == 0.5
    assert np.mean(scores) == pytest.approx(0.625)


def test_iqm_ci_of_a_row_over_tries_and_columns():
    # 3 tries x 4 columns; per-try rates 0.1, 0.2, 0.3 on c0 and 0.6, 0.7, 0.8 on c1, 0 on c2, 1 on c3
    rows = frame(episodes("A", "c0", [rate(1), rate(2), rate(3)]), episodes("A", "c1", [rate(6), rate(7), rate(8)]),
                 episodes("A", "c2", NONE), episodes("A", "c3", ALL), episodes("B", "c0", ALL))
    assert sorted(aggregate.run_scores(rows, "A")) == pytest.approx([0, 0, 0, .1, .2, .3, .6, .7, .8, 1, 1, 1])
    out = aggregate.iqm_ci(rows, n_boot=N_BOOT)
    a, b = out.loc["A"], out.loc["B"]
    assert a["iqm"] == pytest.approx(np.mean([.1, .2, .3, .6, .7, .8]))  # 3 cut from each end of 12
    assert a["ci_low"] < a["iqm"] < a["ci_high"]
    assert (a["n_runs"], a["n_cols"], bool(a["complete"])) == (12, 4, True)
    assert (b["iqm"], b["ci_low"], b["ci_high"], b["n_runs"], bool(b["complete"])) == (1.0, 1.0, 1.0, 3, False)


def test_iqm_ci_is_deterministic_and_leaves_the_cell_intervals_alone():
    rows = frame(episodes("A", "c0", [rate(3), rate(5), rate(8)]), episodes("A", "c1", [rate(4), rate(6), rate(2)]))
    cells = stats.cell_ci(rows, n_boot=N_BOOT)
    first = aggregate.iqm_ci(rows, n_boot=N_BOOT, seed=7)
    pd.testing.assert_frame_equal(first, aggregate.iqm_ci(rows.iloc[::-1], n_boot=N_BOOT, seed=7))
    pd.testing.assert_frame_equal(cells, stats.cell_ci(rows, n_boot=N_BOOT))


# ---------------------------------------------------------------------------------------------------------- profile
def test_performance_profile_is_the_fraction_of_runs_above_tau():
    rows = frame(episodes("A", "c0", [rate(2), rate(5), rate(8)]), episodes("A", "c1", ALL))
    prof = aggregate.performance_profile(rows, taus=[0.0, 0.2, 0.5, 0.9, 1.0], n_boot=N_BOOT)["A"]
    assert list(prof["fraction"]) == pytest.approx([1.0, 5 / 6, 4 / 6, 3 / 6, 0.0])  # runs .2 .5 .8 1 1 1
    assert (prof["ci_low"] <= prof["fraction"]).all() and (prof["fraction"] <= prof["ci_high"]).all()
    assert int(prof["n_runs"].iloc[0]) == 6


def test_probability_of_improvement_of_clearly_separated_rows():
    rows = frame(episodes("A", "c0", ALL), episodes("B", "c0", NONE), episodes("A", "c1", [rate(9)] * 3),
                 episodes("B", "c1", [rate(1)] * 3))
    p = stats.probability_of_improvement(rows, "A", "B", n_boot=N_BOOT)
    assert p["p"] == pytest.approx(np.mean([1.0, 0.5 + 0.5 * (0.9 - 0.1)]))  # 0.5 + (p - q) / 2 per column
    assert p["ci_low"] > 0.5 and p["n_cols"] == 2
    worse = stats.probability_of_improvement(rows, "B", "A", n_boot=N_BOOT)
    assert worse["p"] == pytest.approx(1.0 - p["p"]) and worse["ci_high"] < 0.5


# ------------------------------------------------------------------------------------------------ cross-task glue
def _table(methods_on: str) -> TableSpec:
    labels = [("A", "c0"), ("A", "c1"), ("B", "c0"), ("B", "c1")]
    if methods_on == "cols":  # rows are tasks, columns methods (table 2)
        entries = tuple(Entry(c, m, m.lower(), c) for m, c in labels)
        return TableSpec("toy", "toy", "success", entries, ("c0", "c1"), ("A", "B"), methods_on="cols",
                         aggregates=True)
    entries = tuple(Entry(m, c, m.lower(), c) for m, c in labels)
    return TableSpec("toy", "toy", "success", entries, ("A", "B"), ("c0", "c1"), aggregates=True)


def _md(df: pd.DataFrame) -> str:
    return df.to_csv(index=False)


def _inputs(methods_on: str):
    cells = [episodes("A", "c0", [rate(2), rate(4), rate(6)]), episodes("A", "c1", [rate(8)] * 3),
             episodes("B", "c0", NONE)]  # B on c1 is not run
    eps = frame(*cells)
    status = [("A", "c0", "done"), ("A", "c1", "done"), ("B", "c0", "done"), ("B", "c1", "not run")]
    if methods_on == "cols":
        eps = eps.rename(columns={"row": "col", "col": "row"})
        status = [(c, m, s) for m, c, s in status]
    return eps, pd.DataFrame([{"row": r, "col": c, "status": s} for r, c, s in status])


def test_add_iqm_adds_a_column_when_methods_are_rows():
    table = _table("rows")
    eps, summary = _inputs("rows")
    before = pd.DataFrame({"": ["A", "A (paper)", "B", "B (paper)"], "c0": ["x"] * 4, "c1": ["y"] * 4})
    after, lines = add_iqm(table, before, eps, summary, 100.0, 1, _md, n_boot=N_BOOT)
    pd.testing.assert_frame_equal(after[before.columns], before)  # the old cells as they were
    # A's runs .2 .4 .6 .8 .8 .8: one cut from each end -> mean(.4 .6 .8 .8) = 65; B has c1 missing: marked
    assert list(after["IQM"]) == ["65.0", "", "0.0 *", ""]
    assert any('A,"65.0 [' in line for line in lines) and any("toy_profile.png" in line for line in lines)


def test_add_iqm_adds_a_row_when_methods_are_columns_and_skips_other_tables():
    table = _table("cols")
    eps, summary = _inputs("cols")
    before = pd.DataFrame({"": ["c0", "c0 (paper)"], "A": ["x", "x"], "B": ["y", "y"]})
    after, _ = add_iqm(table, before, eps, summary, 100.0, 1, _md, n_boot=N_BOOT)
    pd.testing.assert_frame_equal(after.iloc[:2], before)
    assert after.iloc[2].to_dict() == {"": "IQM", "A": "65.0", "B": "0.0 *"}
    plain = TableSpec("toy", "toy", "success", table.entries, table.rows, table.cols, methods_on="cols")
    same, lines = add_iqm(plain, before, eps, summary, 100.0, 1, _md)
    assert same is before and lines == []


def test_profile_figure_is_written_for_a_cross_task_table(tmp_path):
    eps, summary = _inputs("rows")
    path = profile_figure(_table("rows"), eps, summary, tmp_path, "toy", n_boot=N_BOOT)
    assert path == tmp_path / "toy_profile.png" and path.stat().st_size > 1000
    assert profile_chart({}, tmp_path / "empty.png", "no runs").is_file()
