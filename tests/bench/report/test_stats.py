"""bench.report.stats (stratified-bootstrap CIs, probability of improvement) and bench.report.figures, on hand-made frames."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bench.report import stats
from bench.report.figures import bar_chart, goal_curve

N_BOOT = 500  # enough for the checks below, keeps the file well under its time budget


def episodes(row, col, successes, method=None, task=None, ghost=None):
    """Episodes of one cell: ``successes`` is a list (one per try) of per-episode outcomes (bools)."""
    out = []
    for t, outcomes in enumerate(successes):
        for s, ok in enumerate(outcomes):
            out.append({"row": row, "col": col, "method": method or row, "task": task or col, "try": t,
                        "seed": 1000 * t + s, "success": bool(ok),
                        "ghost_l2": np.nan if ghost is None else ghost[t][s]})
    return out


def frame(*cells):
    return pd.DataFrame([r for c in cells for r in c])


def rate(k, n=10):
    return [True] * k + [False] * (n - k)


ALL = [rate(10)] * 3
NONE = [rate(0)] * 3
HALF = [rate(5)] * 3


# ------------------------------------------------------------------------------------------------------------ cell_ci
def test_all_success_ci_is_one_and_all_failure_zero():
    out = stats.cell_ci(frame(episodes("A", "c", ALL), episodes("B", "c", NONE)), n_boot=N_BOOT)
    assert list(out.index) == [("A", "c"), ("B", "c")]
    a, b = out.loc[("A", "c")], out.loc[("B", "c")]
    assert (a["mean"], a["std"], a["ci_low"], a["ci_high"]) == (1.0, 0.0, 1.0, 1.0)
    assert (b["mean"], b["std"], b["ci_low"], b["ci_high"]) == (0.0, 0.0, 0.0, 0.0)
    assert (a["n_tries"], a["n_episodes"]) == (3, 30)


def test_half_cell_ci_contains_half_with_plausible_width():
    out = stats.cell_ci(frame(episodes("A", "c", HALF)), n_boot=2000).loc[("A", "c")]
    assert out["mean"] == 0.5 and out["std"] == 0.0
    assert out["ci_low"] < 0.5 < out["ci_high"]
    # binomial SE with 30 episodes: sqrt(.25/30) = 0.091 -> 95% width ~0.36 (stratifying by try keeps that SE
    # when the tries agree, as here; it is smaller when they differ)
    width = out["ci_high"] - out["ci_low"]
    assert 0.25 < width < 0.45, width


def test_mean_and_std_are_numpy_over_per_try_rates():
    tries = [rate(3), rate(7), rate(9, 9)]  # unequal episode count in the last try
    out = stats.cell_ci(frame(episodes("A", "c", tries)), n_boot=N_BOOT).loc[("A", "c")]
    per_try = np.array([0.3, 0.7, 1.0])
    assert out["mean"] == pytest.approx(per_try.mean())
    assert out["std"] == pytest.approx(np.std(per_try))  # population std, ddof=0
    assert out["ci_low"] <= out["mean"] <= out["ci_high"]
    assert out["n_episodes"] == 29


def test_deterministic_for_a_seed_and_independent_of_row_order_and_other_cells():
    f = frame(episodes("A", "c", [rate(3), rate(6), rate(8)]), episodes("B", "c", HALF))
    one = stats.cell_ci(f, n_boot=N_BOOT, seed=3)
    pd.testing.assert_frame_equal(one, stats.cell_ci(f, n_boot=N_BOOT, seed=3))
    shuffled = f.sample(frac=1.0, random_state=1).reset_index(drop=True)
    pd.testing.assert_frame_equal(one.loc[[("A", "c")]], stats.cell_ci(shuffled, n_boot=N_BOOT, seed=3).loc[[("A", "c")]])
    alone = stats.cell_ci(f[f["row"] == "A"], n_boot=N_BOOT, seed=3)
    pd.testing.assert_frame_equal(one.loc[[("A", "c")]], alone)
    other = stats.cell_ci(f, n_boot=N_BOOT, seed=4)
    assert (other["ci_low"] != one["ci_low"]).any() or (other["ci_high"] != one["ci_high"]).any()


def test_ghost_l2_ignores_nan_and_all_nan_cell_is_nan():
    ghost = [[0.1, 0.3, np.nan], [0.2, np.nan, np.nan], [np.nan] * 3]
    f = frame(episodes("A", "c", [rate(3, 3)] * 3, ghost=ghost), episodes("DP", "c", [rate(3, 3)] * 3))
    out = stats.cell_ci(f, value="ghost_l2", n_boot=N_BOOT)
    a = out.loc[("A", "c")]
    assert a["mean"] == pytest.approx(np.mean([0.2, 0.2])) and a["std"] == pytest.approx(0.0)
    assert (a["n_tries"], a["n_episodes"]) == (2, 3)
    assert 0.1 <= a["ci_low"] <= a["ci_high"] <= 0.3
    dp = out.loc[("DP", "c")]
    assert np.isnan(dp["mean"]) and np.isnan(dp["ci_low"]) and dp["n_episodes"] == 0


def test_bad_arguments():
    f = frame(episodes("A", "c", HALF))
    with pytest.raises(KeyError):
        stats.cell_ci(f.drop(columns="try"))
    with pytest.raises(ValueError):
        stats.cell_ci(f, level=1.5)
    with pytest.raises(ValueError):
        stats.cell_ci(f, n_boot=0)


# ------------------------------------------------------------------------------------------------------- aggregate
def test_aggregate_is_mean_over_columns_with_ci():
    f = frame(episodes("A", "c1", ALL), episodes("A", "c2", HALF), episodes("B", "c1", NONE))
    out = stats.aggregate_ci(f, n_boot=N_BOOT)
    a = out.loc["A"]
    assert a["mean"] == pytest.approx(0.75) and a["std"] == pytest.approx(0.0)
    assert a["ci_low"] < 0.75 < a["ci_high"]
    assert (a["n_cols"], a["complete"], a["n_episodes"]) == (2, True, 60)
    # averaging halves the half cell's bootstrap spread
    cell = stats.cell_ci(f, n_boot=N_BOOT).loc[("A", "c2")]
    assert a["ci_high"] - a["ci_low"] == pytest.approx((cell["ci_high"] - cell["ci_low"]) / 2)
    b = out.loc["B"]
    assert (b["mean"], b["ci_low"], b["ci_high"], b["n_cols"], b["complete"]) == (0.0, 0.0, 0.0, 1, False)


def test_aggregate_std_over_tries_of_column_average():
    f = frame(episodes("A", "c1", [rate(2), rate(4), rate(6)]), episodes("A", "c2", [rate(8), rate(8), rate(10)]))
    a = stats.aggregate_ci(f, rows="A", cols=["c1", "c2"], n_boot=N_BOOT).loc["A"]
    per_try = np.array([(0.2 + 0.8) / 2, (0.4 + 0.8) / 2, (0.6 + 1.0) / 2])
    assert a["mean"] == pytest.approx(per_try.mean()) and a["std"] == pytest.approx(np.std(per_try))


# ------------------------------------------------------------------------------------------ probability of improvement
def test_poi_self_is_half_and_extremes_are_one_and_zero():
    f = frame(episodes("A", "c1", [rate(3), rate(6), rate(8)]), episodes("A", "c2", HALF),
              episodes("W", "c1", ALL), episodes("W", "c2", ALL), episodes("L", "c1", NONE), episodes("L", "c2", NONE))
    me = stats.probability_of_improvement(f, "A", "A", ["c1", "c2"], n_boot=N_BOOT)
    assert me["p"] == 0.5 and me["ci_low"] < 0.5 < me["ci_high"] and me["n_cols"] == 2
    win = stats.probability_of_improvement(f, "W", "L", ["c1", "c2"], n_boot=N_BOOT)
    assert (win["p"], win["ci_low"], win["ci_high"]) == (1.0, 1.0, 1.0)
    lose = stats.probability_of_improvement(f, "L", "W", None, n_boot=N_BOOT)
    assert (lose["p"], lose["ci_low"], lose["ci_high"]) == (0.0, 0.0, 0.0)


def test_poi_closed_form_for_binary_and_average_over_columns():
    f = frame(episodes("A", "c1", [rate(8)] * 3), episodes("B", "c1", [rate(2)] * 3),
              episodes("A", "c2", HALF), episodes("B", "c2", HALF), episodes("A", "c3", ALL))
    r = stats.probability_of_improvement(f, "A", "B", ["c1", "c2", "c3"], n_boot=N_BOOT)
    # c1: 0.5 + (0.8 - 0.2)/2 = 0.8; c2: 0.5; c3 not shared
    assert r["p"] == pytest.approx((0.8 + 0.5) / 2) and r["n_cols"] == 2
    assert r["ci_low"] < r["p"] < r["ci_high"]
    r2 = stats.probability_of_improvement(f, "A", "B", ["c1", "c2", "c3"], n_boot=N_BOOT)
    assert r == r2
    none = stats.probability_of_improvement(f, "A", "B", ["c3"], n_boot=N_BOOT)
    assert none["n_cols"] == 0 and np.isnan(none["p"])


def test_mann_whitney_generic_matches_closed_form_and_brute_force():
    rng = np.random.default_rng(0)
    xs = [rng.integers(0, 2, n).astype(float) for n in (10, 10, 7)]
    ys = [rng.integers(0, 2, n).astype(float) for n in (10, 9)]
    one = lambda s: [a[None, :] for a in s]  # noqa: E731
    closed = stats._mann_whitney(one(xs), one(ys), binary=True)[0]
    generic = stats._mann_whitney(one(xs), one(ys), binary=False)[0]
    assert generic == pytest.approx(closed)
    # continuous values with ties: brute force over (try-weighted) episode pairs
    xs = [np.array([0.1, 0.5, 0.5]), np.array([0.9, 0.2])]
    ys = [np.array([0.5, 0.2]), np.array([0.3])]
    brute = 0.0
    for tx in xs:
        for x in tx:
            for ty in ys:
                for y in ty:
                    brute += ((x > y) + 0.5 * (x == y)) / (len(xs) * len(tx) * len(ys) * len(ty))
    assert stats._mann_whitney(one(xs), one(ys), binary=False)[0] == pytest.approx(brute)


# -------------------------------------------------------------------------------------------------- comparison table
def test_comparison_table_marks_real_differences():
    f = frame(episodes("ours", "c1", ALL), episodes("ours", "c2", [rate(9)] * 3),
              episodes("weak", "c1", [rate(1)] * 3), episodes("weak", "c2", [rate(2)] * 3),
              episodes("close", "c1", [rate(9)] * 3), episodes("close", "c2", [rate(9)] * 3),
              episodes("same", "c1", ALL), episodes("same", "c2", [rate(9)] * 3))
    t = stats.comparison_table(f, "ours", ["c1", "c2"], n_boot=N_BOOT)
    assert list(t.index) == ["weak", "close", "same"]
    assert t.loc["weak", "significant"] and t.loc["weak", "diff_ci_low"] > 0
    assert t.loc["weak", "diff"] == pytest.approx((1.0 + 0.9) / 2 - (0.1 + 0.2) / 2)
    assert t.loc["weak", "p_improve"] == pytest.approx(0.5 + t.loc["weak", "diff"] / 2)
    assert not t.loc["close", "significant"] and t.loc["close", "diff_ci_low"] <= 0 <= t.loc["close", "diff_ci_high"]
    assert t.loc["same", "p_improve"] == 0.5 and not t.loc["same", "significant"]
    for r in t.index:
        assert t.loc[r, "p_ci_low"] <= t.loc[r, "p_improve"] <= t.loc[r, "p_ci_high"]
        # binary outcomes: the diff's replicates are 2 (P - 0.5), so the intervals agree
        assert t.loc[r, "diff_ci_low"] == pytest.approx(2 * (t.loc[r, "p_ci_low"] - 0.5))
    pd.testing.assert_frame_equal(t, stats.comparison_table(f, "ours", ["c1", "c2"], n_boot=N_BOOT))


# ------------------------------------------------------------------------------------------------------------ figures
def _png_ok(path):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert path.stat().st_size < 200_000
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_bar_chart_with_paper_and_missing_cells(tmp_path):
    f = frame(episodes("A", "Open 30°", [rate(3), rate(6), rate(8)]), episodes("A", "Open 90°", ALL),
              episodes("B", "Open 30°", HALF))  # B at 90° not run
    summary = stats.cell_ci(f, n_boot=50)
    paper = pd.DataFrame({"mean": [0.6, 0.95, 0.4, 0.7]},
                         index=pd.MultiIndex.from_tuples([("A", "Open 30°"), ("A", "Open 90°"), ("B", "Open 30°"),
                                                          ("B", "Open 90°")], names=["row", "col"]))
    out = bar_chart(summary, tmp_path / "figs" / "door.png", "Door", paper=paper)
    assert out == tmp_path / "figs" / "door.png"
    _png_ok(out)
    # nothing run yet, grid given explicitly; and a summary without paper
    empty = summary.iloc[:0]
    _png_ok(bar_chart(empty, tmp_path / "empty.png", "nothing yet", paper=paper, rows=["A", "B"]))
    _png_ok(bar_chart(summary, tmp_path / "plain.png", "plain"))


def test_goal_curve_from_angle_column_and_from_task_ids(tmp_path):
    cells = []
    for angle, ka, kb in ((30, 9, 4), (60, 8, 3), (90, 10, 9), (120, 5, 0)):
        cells.append(episodes("DexHandDiff", f"Open {angle}°", [rate(ka), rate(ka - 1), rate(ka)],
                              task=f"door_open@{angle}"))
        cells.append(episodes("Diffuser", f"Open {angle}°", [rate(kb)] * 3, task=f"door_open@{angle}"))
    f = frame(*cells)
    _png_ok(goal_curve(f, tmp_path / "by_task.png", "Door: success vs angle"))
    g = f.assign(angle_deg=f["task"].str.split("@").str[1].astype(float))
    paper = pd.DataFrame({"row": ["DexHandDiff", "Diffuser"], "angle_deg": [30, 30], "mean": [0.9, 0.5]})
    _png_ok(goal_curve(g, tmp_path / "by_col.png", "Door", paper=paper))


def test_bar_chart_fractions_and_percent_draw_the_same(tmp_path):
    import matplotlib.image as mpimg

    f = frame(episodes("A", "c1", [rate(3), rate(6), rate(8)]), episodes("B", "c1", HALF), episodes("A", "c2", ALL))
    summary = stats.cell_ci(f, n_boot=50)[["mean", "std"]]
    paper = pd.DataFrame({"mean": [0.6, 0.4]}, index=pd.MultiIndex.from_tuples([("A", "c1"), ("B", "c2")]))
    a = bar_chart(summary, tmp_path / "frac.png", "t", paper=paper)
    b = bar_chart(summary * 100, tmp_path / "pct.png", "t", paper=paper * 100)
    assert np.array_equal(mpimg.imread(a), mpimg.imread(b))
    ghost = stats.cell_ci(f.assign(ghost_l2=0.02), value="ghost_l2", n_boot=50)
    _png_ok(bar_chart(ghost, tmp_path / "ghost.png", "ghost", ylabel="ghost-state L2"))
