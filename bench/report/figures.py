"""Figures for the tables: grouped success bars per table, success vs goal (the door's opening angle), and the
performance profile of the cross-task tables (fraction of runs above each success threshold).

Drawn with matplotlib's object API on an Agg canvas (no pyplot, no screen, the global backend untouched), saved
as PNG at ~120 dpi atomically (temporary file in the target folder, then ``os.replace``), so a reader never sees a
half-written figure. ``bar_chart`` takes fractions (``bench.report.stats.cell_ci``'s output) or values already in the
plotted units; see its ``scale``. ``goal_curve`` computes fractions from episodes and draws them times ``scale``.
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from bench.report.stats import per_try_means

__all__ = ["bar_chart", "goal_curve", "profile_chart"]

DPI = 120
_NOT_RUN = "x"  # marker drawn at the foot of a cell that has not been run


def _umask() -> int:
    """The process umask, read without setting it (os.umask would change it for every thread meanwhile)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format="png", dpi=DPI, bbox_inches="tight")
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; give it the mode a plain open() would
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _labels(index: pd.MultiIndex | None, level: int) -> list:
    return [] if index is None else list(pd.unique(index.get_level_values(level)))


def _merge_order(*lists) -> list:
    out = []
    for lst in lists:
        out.extend(x for x in lst if x not in out)
    return out


def _auto_scale(df: pd.DataFrame | None, ylabel: str) -> float:
    if df is None or "%" not in ylabel or "mean" not in df.columns:
        return 1.0
    v = pd.to_numeric(df["mean"], errors="coerce").to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    return 100.0 if v.size == 0 or (v.min() >= 0.0 and v.max() <= 1.0) else 1.0


def bar_chart(summary: pd.DataFrame, path, title: str, ylabel: str = "success (%)", paper: pd.DataFrame | None = None,
              rows=None, cols=None, scale: float | None = None, paper_scale: float | None = None) -> Path:
    """Grouped bars: x = columns, one bar per row, error bars = ``std``; the paper's values as hollow markers.

    ``summary`` is indexed by (row, col) with ``mean`` and ``std`` (``bench.report.stats.cell_ci``). ``paper``, if given,
    has the same index and a ``mean`` column. Drawn values are ``mean * scale`` (std likewise) and paper
    ``mean * paper_scale``; each left None is chosen per frame: 100 when ``ylabel`` has a "%" and every finite value
    of that frame is within [0, 1] (fractions), else 1 (already in the plotted units, e.g. percent, ghost L2, Hz).
    A frame in percent whose values all lie in [0, 1] would be read as fractions; for success rates of 30 episodes
    that means all 0, where the two readings agree. ``rows`` / ``cols`` fix the grid and its order (default:
    the union of the labels in ``summary`` and ``paper``, in order of appearance). A cell of the grid missing from
    ``summary`` (not yet run) gets no bar, only a small "x" at its foot, and the legend then lists "not run"; a cell
    present with a NaN mean (e.g. ghost_l2 of a planner without states) gets nothing. Returns the path.
    """
    scale = _auto_scale(summary, ylabel) if scale is None else float(scale)
    paper_scale = _auto_scale(paper, ylabel) if paper_scale is None else float(paper_scale)
    s_idx = summary.index if len(summary) else None
    p_idx = paper.index if paper is not None and len(paper) else None
    rows = list(rows) if rows is not None else _merge_order(_labels(s_idx, 0), _labels(p_idx, 0))
    cols = list(cols) if cols is not None else _merge_order(_labels(s_idx, 1), _labels(p_idx, 1))
    have = {k: (summary.at[k, "mean"], summary.at[k, "std"] if "std" in summary.columns else np.nan)
            for k in (summary.index if len(summary) else [])}
    ref = {} if paper is None else {k: paper.at[k, "mean"] for k in paper.index}

    n_r, n_c = max(len(rows), 1), max(len(cols), 1)
    fig = Figure(figsize=(min(2.0 + 1.1 * n_c * max(1.0, n_r / 3), 14.0), 3.6))
    ax = fig.add_subplot()
    width = 0.8 / n_r
    colors = [f"C{i % 10}" for i in range(n_r)]
    x = np.arange(len(cols))
    not_run = paper_drawn = False
    top = 0.0
    for i, row in enumerate(rows):
        pos = x - 0.4 + width * (i + 0.5)
        means = np.array([float(have[(row, c)][0]) * scale if (row, c) in have else np.nan for c in cols])
        stds = np.array([float(have[(row, c)][1]) * scale if (row, c) in have else np.nan for c in cols])
        ok = np.isfinite(means)
        if ok.any():
            err = np.where(np.isfinite(stds[ok]), stds[ok], 0.0)
            ax.bar(pos[ok], means[ok], width * 0.92, yerr=err, color=colors[i],
                   error_kw={"elinewidth": 0.8, "capsize": 2, "ecolor": "0.25"})
            top = max(top, float(np.nanmax(means[ok] + err)))
        missing = np.array([(row, c) not in have for c in cols], dtype=bool)
        if missing.any():
            not_run = True
            ax.plot(pos[missing], np.zeros(missing.sum()), linestyle="none", marker=_NOT_RUN, color=colors[i],
                    markersize=5, clip_on=False)
        pv = np.array([float(ref[(row, c)]) * paper_scale if (row, c) in ref else np.nan for c in cols])
        pok = np.isfinite(pv)
        if pok.any():
            paper_drawn = True
            ax.plot(pos[pok], pv[pok], linestyle="none", marker="D", markersize=5, markerfacecolor="none",
                    markeredgecolor="black", markeredgewidth=1.0)
            top = max(top, float(pv[pok].max()))

    ax.set_xticks(x, [str(c) for c in cols], fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if "%" in ylabel and top <= 100.0:
        ax.set_ylim(0, 105)
    else:
        ax.set_ylim(0, top * 1.08 if top > 0 else 1.0)
    ax.grid(axis="y", linewidth=0.4, alpha=0.5)
    ax.set_axisbelow(True)
    handles = [Patch(color=colors[i]) for i in range(len(rows))]  # every row listed, run or not
    labels = [str(r) for r in rows]
    if paper_drawn:
        handles.append(Line2D([], [], linestyle="none", marker="D", markerfacecolor="none", markeredgecolor="black"))
        labels.append("paper")
    if not_run:
        handles.append(Line2D([], [], linestyle="none", marker=_NOT_RUN, color="0.3"))
        labels.append("not run")
    if handles:
        ax.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    return _save(fig, path)


def _goal_values(frame: pd.DataFrame, x: str) -> pd.Series:
    """The numeric goal per episode: column ``x``, else the number after '@' in the task id (door_open@30 -> 30)."""
    if x in frame.columns:
        return pd.to_numeric(frame[x], errors="coerce").astype(float)
    if "task" not in frame.columns:
        raise KeyError(f"episodes frame has neither a {x!r} column nor task ids to read it from")
    pat = re.compile(r"@([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)")

    def parse(t):
        m = pat.search(str(t))
        return float(m.group(1)) if m else np.nan

    return frame["task"].map(parse).astype(float)


def goal_curve(frame: pd.DataFrame, path, title: str, x: str = "angle_deg", value: str = "success",
               by: str = "row", xlabel: str | None = None, ylabel: str = "success (%)", scale: float = 100.0,
               paper: pd.DataFrame | None = None, paper_scale: float | None = None) -> Path:
    """Success (mean over tries, shaded +-std over tries) vs a numeric goal column, one line per ``by`` value.

    ``frame`` is an episodes frame; the goal is column ``x`` or, if absent, the number after '@' in ``task``
    (``door_open@30`` -> 30). Each point: the per-try means over the episodes at that goal, then their mean and
    population std (as ``bench.report.stats.cell_ci``). ``paper``, if given, is a frame with columns ``by``, ``x`` and
    ``mean`` drawn as hollow markers in each line's colour. Returns the path.
    """
    paper_scale = scale if paper_scale is None else paper_scale
    df = frame.copy()
    df["_goal"] = _goal_values(df, x)
    df = df[np.isfinite(df["_goal"].to_numpy())]
    lines = list(pd.unique(frame[by]))
    pt = per_try_means(df, (by, "_goal"), value) if len(df) else pd.DataFrame(columns=[by, "_goal", "try", "mean"])
    stat = pt.groupby([by, "_goal"], sort=False)["mean"].agg(mean="mean", std=lambda v: float(np.std(v, ddof=0)))
    stat = stat.reset_index()

    fig = Figure(figsize=(5.2, 3.4))
    ax = fig.add_subplot()
    for i, key in enumerate(lines):
        color = f"C{i % 10}"
        s = stat[stat[by] == key].sort_values("_goal")
        if len(s):
            g, m, sd = s["_goal"].to_numpy(), s["mean"].to_numpy() * scale, s["std"].to_numpy() * scale
            ax.plot(g, m, marker="o", markersize=3.5, linewidth=1.4, color=color, label=str(key))
            ax.fill_between(g, m - sd, m + sd, color=color, alpha=0.18, linewidth=0)
        if paper is not None and len(paper):
            ps = paper[paper[by] == key]
            if len(ps):
                ax.plot(pd.to_numeric(ps[x]).to_numpy(float), ps["mean"].to_numpy(float) * paper_scale,
                        linestyle="none", marker="D", markersize=5, markerfacecolor="none", markeredgecolor=color)
    ax.set_xlabel(xlabel or ("opening angle (deg)" if x == "angle_deg" else x))
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if scale == 100.0 and "%" in ylabel:
        ax.set_ylim(-2, 102)
    ax.grid(linewidth=0.4, alpha=0.5)
    handles, labels = ax.get_legend_handles_labels()
    if paper is not None and len(paper):
        handles.append(Line2D([], [], linestyle="none", marker="D", markerfacecolor="none", markeredgecolor="black"))
        labels.append("paper")
    if handles:
        ax.legend(handles, labels, fontsize=7, loc="best", frameon=False)
    return _save(fig, path)


def profile_chart(profiles: dict, path, title: str, xlabel: str = "success threshold τ (%)",
                  ylabel: str = "fraction of runs with score > τ", scale: float = 100.0) -> Path:
    """The performance profile (rliable's score distribution): one step line per row, its pointwise bootstrap
    interval shaded. ``profiles`` maps a row label to ``bench.report.aggregate.performance_profile``'s frame
    (indexed by tau, columns fraction, ci_low, ci_high, n_runs); tau is drawn times ``scale``. Returns the path."""
    fig = Figure(figsize=(5.2, 3.4))
    ax = fig.add_subplot()
    for i, (row, prof) in enumerate(profiles.items()):
        color = f"C{i % 10}"
        tau = prof.index.to_numpy(dtype=float) * scale
        runs = int(prof["n_runs"].iloc[0]) if len(prof) else 0
        ax.step(tau, prof["fraction"].to_numpy(float), where="post", linewidth=1.4, color=color,
                label=f"{row} ({runs} runs)")
        ax.fill_between(tau, prof["ci_low"].to_numpy(float), prof["ci_high"].to_numpy(float), step="post",
                        color=color, alpha=0.15, linewidth=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(linewidth=0.4, alpha=0.5)
    if profiles:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    return _save(fig, path)
