"""Cross-task aggregates of a row's runs: the interquartile mean (IQM) and the performance profile, with intervals.

After rliable (Agarwal et al., NeurIPS 2021), whose point estimates these are, computed with numpy (see
``bench/report/stats.py`` for why rliable itself is not a dependency):

* a *run score* is one try's mean on one column (task or goal): a row with 3 tries on 4 columns has 12 runs;
* ``iqm`` -- the 25 % trimmed mean of a row's run scores, flattened over (try, column): ``int(n / 4)`` scores cut
  from each end of the sorted scores and the rest averaged (rliable's ``aggregate_iqm``, i.e.
  ``scipy.stats.trim_mean(scores, 0.25, axis=None)``). Unlike the mean it ignores the best and the worst quarter
  of the runs, so one outlying task or try moves it less; unlike the median it uses half the runs;
* ``profile`` -- the performance profile (rliable's score distribution, ``run_score_deviation``): for every
  threshold tau, the fraction of the row's runs whose score is greater than tau.

Intervals: percentile intervals of the stratified bootstrap ``stats`` uses for the cells: the episodes of every
(column, try) resampled within it, the run scores and then the aggregate recomputed per replicate. rliable
resamples runs within tasks instead; with 3 tries per cell that gives a degenerate interval (see ``stats``).
Each (row, column) draws from its own generator (seeded from seed, role, row and column labels), so a row's
interval does not depend on the other rows or on the frame's order.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from bench.report.stats import _as_list, _check, _check_boot, _check_level, _interval, _order, _resample, _rng, \
    _strata

__all__ = ["iqm", "run_scores", "iqm_ci", "performance_profile", "TAUS"]

_ROLE_AGGREGATE = 3  # a generator stream of its own: the cell CIs (role 0) stay as they were
TAUS = np.linspace(0.0, 1.0, 101)  # thresholds of a success-rate profile


def iqm(scores, axis: int | None = None) -> np.ndarray | float:
    """The 25 % trimmed mean of ``scores`` (flattened when ``axis`` is None): ``int(n / 4)`` values cut from each end
    of the sorted values, the rest averaged. NaN for no values."""
    x = np.asarray(scores, dtype=float)
    if axis is None:
        x, axis = x.reshape(-1), 0
    x = np.sort(np.moveaxis(x, axis, -1), axis=-1)
    n = x.shape[-1]
    if n == 0:
        return np.full(x.shape[:-1], np.nan) if x.ndim > 1 else float("nan")
    cut = int(0.25 * n)
    out = x[..., cut:n - cut].mean(axis=-1)
    return float(out) if np.ndim(out) == 0 else out


def _row_strata(strata: dict, row, cols) -> list[tuple[object, list[np.ndarray]]]:
    return [(c, strata[(row, c)]) for c in cols if strata.get((row, c))]


def run_scores(frame: pd.DataFrame, row, cols=None, value: str = "success") -> np.ndarray:
    """The row's run scores: the per-try means of every column it has values for, flattened (try-major per
    column, columns in order)."""
    _check(frame, value)
    cols = _as_list(cols, _order(frame)[1])
    return np.array([s.mean() for _, tries in _row_strata(_strata(frame, value), row, cols) for s in tries])


def _boot_run_scores(have, n_boot: int, seed: int, row) -> np.ndarray:
    """(B, n_runs) bootstrap replicates of the run scores: episodes resampled within each (column, try)."""
    return np.concatenate([np.stack([s.mean(axis=1) for s in _resample(tries, n_boot, _rng(seed, _ROLE_AGGREGATE,
                                                                                             row, c))], axis=1)
                           for c, tries in have], axis=1)


def iqm_ci(frame: pd.DataFrame, rows=None, cols=None, value: str = "success", n_boot: int = 2000,
           level: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """Per row: the IQM of its run scores over ``cols`` with a bootstrap CI. Index: row. Columns: iqm, ci_low,
    ci_high, n_runs, n_cols, complete (every column of ``cols`` has values)."""
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    all_rows, all_cols = _order(frame)
    rows, cols = _as_list(rows, all_rows), _as_list(cols, all_cols)
    strata = _strata(frame, value)
    records = []
    for row in rows:
        have = _row_strata(strata, row, cols)
        if not have:
            records.append({"iqm": np.nan, "ci_low": np.nan, "ci_high": np.nan, "n_runs": 0, "n_cols": 0,
                            "complete": False})
            continue
        point = iqm([s.mean() for _, tries in have for s in tries])
        lo, hi = _interval(iqm(_boot_run_scores(have, n_boot, seed, row), axis=1), level)
        records.append({"iqm": point, "ci_low": lo, "ci_high": hi, "n_runs": sum(len(t) for _, t in have),
                        "n_cols": len(have), "complete": len(have) == len(cols)})
    return pd.DataFrame(records, columns=["iqm", "ci_low", "ci_high", "n_runs", "n_cols", "complete"],
                        index=pd.Index(rows, name="row"))


def _fraction_above(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """(..., T) fraction of the last axis' scores greater than each tau."""
    return (scores[..., None] > taus).mean(axis=-2)


def performance_profile(frame: pd.DataFrame, rows=None, cols=None, taus: Sequence[float] = TAUS,
                        value: str = "success", n_boot: int = 2000, level: float = 0.95,
                        seed: int = 0) -> dict[object, pd.DataFrame]:
    """Per row with values: a frame indexed by tau with ``fraction`` (of its runs scoring above tau), ``ci_low``
    and ``ci_high`` (bootstrap, pointwise), and the run count ``n_runs``."""
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    all_rows, all_cols = _order(frame)
    rows, cols = _as_list(rows, all_rows), _as_list(cols, all_cols)
    taus = np.asarray(taus, dtype=float)
    strata = _strata(frame, value)
    out = {}
    for row in rows:
        have = _row_strata(strata, row, cols)
        if not have:
            continue
        scores = np.array([s.mean() for _, tries in have for s in tries])
        boot = _fraction_above(_boot_run_scores(have, n_boot, seed, row), taus)  # (B, T)
        bands = np.array([_interval(boot[:, j], level) for j in range(len(taus))])
        out[row] = pd.DataFrame({"fraction": _fraction_above(scores, taus), "ci_low": bands[:, 0],
                                 "ci_high": bands[:, 1], "n_runs": len(scores)}, index=pd.Index(taus, name="tau"))
    return out
