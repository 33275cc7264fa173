"""Interval estimates for the tables: stratified-bootstrap CIs and probability of improvement (after rliable).

Written from scratch with numpy, in the spirit of rliable (Agarwal et al., "Deep RL at the Edge of the Statistical
Precipice", NeurIPS 2021). rliable itself is not a dependency: rliable 1.2.0 (its newest release) requires
``arch<8.0``, and arch 7.2.0 does not import under the pinned pandas 3.1.2 (``deprecate_kwarg`` changed signature
in pandas 3); arch 8.0.0 would, but rliable's pin excludes it (docs/protocol.md, "Statistics"). Its procedures
for intervals and the probability of improvement differ from these anyway (runs resampled within tasks, per-try
rates compared); its IQM and performance profile, which are the same formulas, are in ``bench.report.aggregate``.

Input: an *episodes frame*, one row per evaluation episode, with columns ``row`` (table row label), ``col`` (table
column label), ``method``, ``task``, ``try`` (0..2), ``seed``, ``success`` (bool) and ``ghost_l2`` (float or NaN).
A *cell* is one (row, col); it holds up to 3 tries x 10 episodes.

What each number is
-------------------
* ``mean`` -- the paper's number: the mean over tries of the per-try mean (success rate, or mean ghost L2).
* ``std`` -- the paper's +-: the population std (ddof=0) of the per-try means over tries. It measures how much a
  whole re-run (new training, new seeds) moves the number; it is not a confidence interval.
* ``ci_low, ci_high`` -- percentile interval (default 95 %) of a *stratified bootstrap*: in each of ``n_boot``
  replicates, the episodes of every try are resampled with replacement *within that try* (same count as the try
  had), and the statistic (mean of per-try means) is recomputed from the resampled episodes.

Why episodes within tries
-------------------------
rliable bootstraps over runs (here: tries) stratified by task. With only 3 tries per cell, resampling tries gives at
most 10 distinct replicates (multisets of 3 out of 3) and a degenerate interval, so we resample the episodes
instead, keeping each try a stratum: the try structure (and its weight of 1/n_tries in the mean) is preserved and
each replicate has the same design as the real evaluation. Consequence: the interval reflects episode-level
sampling noise (which initial states a try happened to draw, how the stochastic sampler fell) given the trained
models; it does not resample the training runs themselves, whose spread is what ``std`` shows. NaN values (e.g.
``ghost_l2`` of a planner that predicts no states) are dropped before anything is computed; a try left with no
values is dropped too.

* ``aggregate_ci`` -- a row's average over several columns (the table's "Average"): the mean over columns of the
  cell means; bootstrap stratified by (col, try), i.e. every (col, try) resampled on its own, then the average over
  columns of the per-cell means recomputed. Its ``std`` is the std over tries of the per-try average over columns
  (try t of every column taken as one re-run of the row), using the tries present in all of the row's columns.
* ``probability_of_improvement`` -- rliable's P(X > Y), per column: X is an episode outcome of the better row, Y
  one of the other row (an episode drawn by picking a try uniformly, then an episode of that try uniformly, so that
  E[X] is the cell's ``mean``), P = P(X > Y) + 0.5 P(X = Y) (Mann-Whitney). For binary success this is, in closed
  form, 0.5 + (p - q) / 2 with p, q the two cells' success rates; so P = 0.5 for a row against itself, 1 for an
  always-succeeding row against an always-failing one. P is averaged over the columns both rows have; its interval
  comes from the same stratified bootstrap, both rows resampled independently (unpaired: conservative when the
  two rows were run on the same seeds).
* ``comparison_table`` -- for every other row: P(ours > row) with its interval, and the difference of the
  column-averaged means (ours - row) with its bootstrap interval; ``significant`` when that interval excludes 0.
  For binary outcomes the difference equals 2 (P - 0.5) in every replicate, so both criteria agree.

Determinism: every cell draws from its own generator, seeded from (seed, role, row, col) -- crc32 of the labels,
not Python's salted hash -- and episodes are ordered by (try, seed) before resampling. The result is the same for a
given seed whatever the frame's row order, and a cell's interval does not change when other cells are added.
"""
from __future__ import annotations

import zlib
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

__all__ = ["cell_ci", "aggregate_ci", "probability_of_improvement", "comparison_table", "per_try_means"]

_ROLE_CELL, _ROLE_X, _ROLE_Y = 0, 1, 2  # generator streams: cell CI / aggregate, better row, other row
_REQUIRED = ("row", "col", "try")


# ----------------------------------------------------------------------------------------------------------- helpers
def _check(frame: pd.DataFrame, value: str) -> None:
    missing = [c for c in (*_REQUIRED, value) if c not in frame.columns]
    if missing:
        raise KeyError(f"episodes frame lacks column(s) {missing}; has {list(frame.columns)}")


def _check_level(level: float) -> float:
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    return level


def _numeric(frame: pd.DataFrame, value: str) -> pd.DataFrame:
    """The frame with a float column ``_v`` (bool -> 0/1, None -> NaN), NaN rows dropped, ordered by (try, seed)."""
    _check(frame, value)
    df = frame.copy()
    df["_v"] = pd.to_numeric(df[value], errors="coerce").astype(float)
    df = df[np.isfinite(df["_v"].to_numpy())]
    keys = ["try", "seed"] if "seed" in df.columns else ["try"]
    return df.sort_values(keys, kind="stable")


def _order(frame: pd.DataFrame) -> tuple[list, list]:
    return list(pd.unique(frame["row"])), list(pd.unique(frame["col"]))


def _strata(frame: pd.DataFrame, value: str) -> dict[tuple, list[np.ndarray]]:
    """(row, col) -> list of per-try value arrays (tries in order, NaN dropped, empty tries dropped)."""
    df = _numeric(frame, value)
    out: dict[tuple, list[np.ndarray]] = {}
    for (row, col, _t), g in df.groupby(["row", "col", "try"], sort=True):
        out.setdefault((row, col), []).append(g["_v"].to_numpy(dtype=float))
    return out


def _rng(seed: int, role: int, *key) -> np.random.Generator:
    words = [int(seed), int(role)] + [zlib.crc32(str(k).encode("utf-8")) for k in key]
    return np.random.default_rng(np.random.SeedSequence(words))


def _resample(strata: Sequence[np.ndarray], n_boot: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Each try's episodes resampled with replacement within the try: a list of (n_boot, n_t) arrays."""
    return [s[rng.integers(0, len(s), size=(n_boot, len(s)))] for s in strata]


def _mean_of_try_means(samples: Sequence[np.ndarray]) -> np.ndarray:
    """(B,) mean over tries of the per-try means, from per-try (B, n_t) arrays."""
    return np.mean([s.mean(axis=1) for s in samples], axis=0)


def _point(strata: Sequence[np.ndarray]) -> tuple[float, float]:
    if not strata:
        return np.nan, np.nan
    rates = np.array([s.mean() for s in strata])
    return float(rates.mean()), float(rates.std(ddof=0))


def _interval(boot: np.ndarray, level: float) -> tuple[float, float]:
    boot = np.asarray(boot, dtype=float)
    if boot.size == 0 or not np.all(np.isfinite(boot)):
        return np.nan, np.nan
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(boot, [a, 100.0 - a])
    return float(lo), float(hi)


def _cell_boot(strata, n_boot, seed, role, row, col) -> np.ndarray:
    return _mean_of_try_means(_resample(strata, n_boot, _rng(seed, role, row, col)))


def _as_list(x, default: list) -> list:
    if x is None:
        return list(default)
    if isinstance(x, str) or not isinstance(x, Iterable):
        return [x]
    return list(x)


def _check_boot(n_boot: int) -> int:
    n_boot = int(n_boot)
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    return n_boot


def per_try_means(frame: pd.DataFrame, keys: Sequence[str] = ("row", "col"), value: str = "success") -> pd.DataFrame:
    """Per-try means: one row per (keys..., try) with columns ``mean`` and ``n`` (NaN values dropped)."""
    keys = list(keys)
    df = _numeric(frame, value)
    for k in keys:
        if k not in df.columns:
            raise KeyError(f"episodes frame lacks column {k!r}")
    g = df.groupby([*keys, "try"], sort=False)["_v"]
    return pd.DataFrame({"mean": g.mean(), "n": g.size()}).reset_index()


# ------------------------------------------------------------------------------------------------------------ public
def cell_ci(frame: pd.DataFrame, value: str = "success", n_boot: int = 2000, level: float = 0.95,
            seed: int = 0) -> pd.DataFrame:
    """Per (row, col): mean, std (over tries, ddof=0), stratified-bootstrap percentile CI, n_tries, n_episodes.

    Index (row, col) in the frame's order of appearance (rows major). A cell whose values are all NaN is kept with
    NaN statistics and n_tries = n_episodes = 0.
    """
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    rows, cols = _order(frame)
    strata = _strata(frame, value)
    present = set(zip(frame["row"], frame["col"]))
    records, index = [], []
    for row in rows:
        for col in cols:
            if (row, col) not in present:
                continue
            s = strata.get((row, col), [])
            mean, std = _point(s)
            lo, hi = _interval(_cell_boot(s, n_boot, seed, _ROLE_CELL, row, col), level) if s else (np.nan, np.nan)
            records.append({"mean": mean, "std": std, "ci_low": lo, "ci_high": hi, "n_tries": len(s),
                            "n_episodes": int(sum(len(x) for x in s))})
            index.append((row, col))
    cols_out = ["mean", "std", "ci_low", "ci_high", "n_tries", "n_episodes"]
    return pd.DataFrame(records, columns=cols_out,
                        index=pd.MultiIndex.from_tuples(index, names=["row", "col"]) if index else
                        pd.MultiIndex.from_arrays([[], []], names=["row", "col"]))


def aggregate_ci(frame: pd.DataFrame, rows=None, cols=None, value: str = "success", n_boot: int = 2000,
                 level: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """Per row: the average over ``cols`` of the cell means, with a bootstrap CI stratified by (col, try).

    ``rows`` / ``cols`` default to all of the frame's (order of appearance); a single label is accepted. Columns a
    row has no values for are left out of its average: ``n_cols`` says how many went in and ``complete`` whether
    that is all of ``cols``. Index: row. Columns: mean, std, ci_low, ci_high, n_cols, complete, n_episodes.
    """
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    all_rows, all_cols = _order(frame)
    rows, cols = _as_list(rows, all_rows), _as_list(cols, all_cols)
    strata = _strata(frame, value)
    pt = per_try_means(frame, ("row", "col"), value)
    records = []
    for row in rows:
        have = [c for c in cols if strata.get((row, c))]
        if not have:
            records.append({"mean": np.nan, "std": np.nan, "ci_low": np.nan, "ci_high": np.nan, "n_cols": 0,
                            "complete": False, "n_episodes": 0})
            continue
        mean = float(np.mean([_point(strata[(row, c)])[0] for c in have]))
        boot = np.mean([_cell_boot(strata[(row, c)], n_boot, seed, _ROLE_CELL, row, c) for c in have], axis=0)
        lo, hi = _interval(boot, level)
        sub = pt[(pt["row"] == row) & pt["col"].isin(have)]
        per_try = sub.groupby("try")["mean"].agg(["mean", "size"])
        per_try = per_try[per_try["size"] == len(have)]["mean"].to_numpy()
        std = float(np.std(per_try, ddof=0)) if per_try.size else np.nan
        records.append({"mean": mean, "std": std, "ci_low": lo, "ci_high": hi, "n_cols": len(have),
                        "complete": len(have) == len(cols),
                        "n_episodes": int(sum(len(x) for c in have for x in strata[(row, c)]))})
    out = pd.DataFrame(records, columns=["mean", "std", "ci_low", "ci_high", "n_cols", "complete", "n_episodes"],
                       index=pd.Index(rows, name="row"))
    return out


def _is_binary(strata: Sequence[np.ndarray]) -> bool:
    return all(np.all((s == 0.0) | (s == 1.0)) for s in strata)


def _weights(samples: Sequence[np.ndarray]) -> np.ndarray:
    """Episode weights: 1 / (n_tries * n_t), so the weighted distribution's mean is the mean of per-try means."""
    return np.concatenate([np.full(s.shape[1], 1.0 / (len(samples) * s.shape[1])) for s in samples])


def _mann_whitney(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], binary: bool, chunk: int = 256) -> np.ndarray:
    """(B,) P(X > Y) + 0.5 P(X = Y) from per-try (B, n_t) samples of the two cells (episodes weighted per try)."""
    if binary:  # Bernoulli(p) vs Bernoulli(q): p(1-q) + 0.5[pq + (1-p)(1-q)] = 0.5 + (p - q) / 2
        return 0.5 + 0.5 * (_mean_of_try_means(xs) - _mean_of_try_means(ys))
    wx, wy = _weights(xs), _weights(ys)
    x, y = np.concatenate(xs, axis=1), np.concatenate(ys, axis=1)
    out = np.empty(x.shape[0])
    for i in range(0, x.shape[0], chunk):
        a, b = x[i:i + chunk, :, None], y[i:i + chunk, None, :]
        score = (a > b) + 0.5 * (a == b)
        out[i:i + chunk] = np.einsum("bij,i,j->b", score, wx, wy)
    return out


def _compare(strata, x_row, y_row, cols, n_boot, seed) -> dict:
    """Point values and bootstrap replicates of P(x > y) and of the mean difference, over the shared columns."""
    shared = [c for c in cols if strata.get((x_row, c)) and strata.get((y_row, c))]
    res = {"cols": shared, "p": np.nan, "p_boot": np.full(n_boot, np.nan), "x_mean": np.nan, "y_mean": np.nan,
           "diff": np.nan, "diff_boot": np.full(n_boot, np.nan)}
    if not shared:
        return res
    p, p_boot, xm, ym, xb, yb = [], [], [], [], [], []
    for c in shared:
        sx, sy = strata[(x_row, c)], strata[(y_row, c)]
        binary = _is_binary(sx) and _is_binary(sy)
        rx = _resample(sx, n_boot, _rng(seed, _ROLE_X, x_row, c))
        ry = _resample(sy, n_boot, _rng(seed, _ROLE_Y, y_row, c))
        p.append(float(_mann_whitney([s[None, :] for s in sx], [s[None, :] for s in sy], binary)[0]))
        p_boot.append(_mann_whitney(rx, ry, binary))
        xm.append(_point(sx)[0])
        ym.append(_point(sy)[0])
        xb.append(_mean_of_try_means(rx))
        yb.append(_mean_of_try_means(ry))
    res.update(p=float(np.mean(p)), p_boot=np.mean(p_boot, axis=0), x_mean=float(np.mean(xm)),
               y_mean=float(np.mean(ym)), diff_boot=np.mean(xb, axis=0) - np.mean(yb, axis=0))
    res["diff"] = res["x_mean"] - res["y_mean"]
    return res


def probability_of_improvement(frame: pd.DataFrame, better_row, other_row, cols=None, n_boot: int = 2000,
                               seed: int = 0, value: str = "success", level: float = 0.95) -> dict:
    """P(better_row > other_row) averaged over ``cols`` (default: all), with a stratified-bootstrap percentile CI.

    Only columns where both rows have values count (``n_cols`` in the result). Returns
    ``dict(p, ci_low, ci_high, n_cols)``; all NaN (n_cols 0) when the rows share no column. For a lower-is-better
    value (ghost_l2) read 1 - p.
    """
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    cols = _as_list(cols, _order(frame)[1])
    r = _compare(_strata(frame, value), better_row, other_row, cols, n_boot, seed)
    lo, hi = _interval(r["p_boot"], level) if r["cols"] else (np.nan, np.nan)
    return {"p": r["p"], "ci_low": lo, "ci_high": hi, "n_cols": len(r["cols"])}


def comparison_table(frame: pd.DataFrame, ours_row, cols=None, value: str = "success", n_boot: int = 2000,
                     level: float = 0.95, seed: int = 0, rows=None) -> pd.DataFrame:
    """Which differences are real: ``ours_row`` against every other row (or ``rows``), over ``cols``.

    Index: the other row. Columns: p_improve, p_ci_low, p_ci_high (P(ours > row), averaged over the shared
    columns), ours_mean, other_mean, diff (= ours_mean - other_mean, both averaged over the shared columns),
    diff_ci_low, diff_ci_high, significant (the diff's CI excludes 0), n_cols (shared columns).
    """
    n_boot, level = _check_boot(n_boot), _check_level(level)
    _check(frame, value)
    all_rows, all_cols = _order(frame)
    cols = _as_list(cols, all_cols)
    others = [r for r in _as_list(rows, all_rows) if r != ours_row]
    strata = _strata(frame, value)
    records = []
    for other in others:
        r = _compare(strata, ours_row, other, cols, n_boot, seed)
        ok = bool(r["cols"])
        plo, phi = _interval(r["p_boot"], level) if ok else (np.nan, np.nan)
        dlo, dhi = _interval(r["diff_boot"], level) if ok else (np.nan, np.nan)
        records.append({"p_improve": r["p"], "p_ci_low": plo, "p_ci_high": phi, "ours_mean": r["x_mean"],
                        "other_mean": r["y_mean"], "diff": r["diff"], "diff_ci_low": dlo, "diff_ci_high": dhi,
                        "significant": bool(ok and (dlo > 0.0 or dhi < 0.0)), "n_cols": len(r["cols"])})
    columns = ["p_improve", "p_ci_low", "p_ci_high", "ours_mean", "other_mean", "diff", "diff_ci_low",
               "diff_ci_high", "significant", "n_cols"]
    return pd.DataFrame(records, columns=columns, index=pd.Index(others, name="row"))
