"""What a cross-task table (``TableSpec.aggregates``: table 2, the ablation) gets beyond its cells: an IQM line in
the table, the IQM's interval in the statistics, and a performance-profile figure (``<table>_profile.png``).

A *method* is a row of the table, or a column where ``methods_on == "cols"`` (table 2); its *runs* are the tries of
its done cells (``bench.report.aggregate``). Only done cells count, as for the Average; a method with cells
missing gets its IQM marked ``*``. The IQM is an addition: the cells, the Average and the intervals beside them are
computed as before.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd

IQM_LABEL = "IQM"


def _by_method(table, episodes: pd.DataFrame, summary: pd.DataFrame) -> tuple[pd.DataFrame, list, list]:
    """(episodes of done cells with ``row`` = method and ``col`` = task, methods, tasks) in the table's order."""
    done = summary.loc[summary["status"] == "done", ["row", "col"]]
    eps = episodes.merge(done, on=["row", "col"])
    if table.methods_on == "cols":
        return eps.rename(columns={"row": "col", "col": "row"}), list(table.cols), list(table.rows)
    return eps, list(table.rows), list(table.cols)


def _iqm(table, episodes, summary, n_boot: int) -> pd.DataFrame | None:
    from bench.report.aggregate import iqm_ci

    eps, methods, tasks = _by_method(table, episodes, summary)
    if eps.empty:
        return None
    return iqm_ci(eps, methods, tasks, value=table.metric, n_boot=n_boot)


def _cell(x, scale: float, digits: int) -> str:
    if x is None or pd.isna(x["iqm"]):
        return "—"
    return f"{x['iqm'] * scale:.{digits}f}{'' if x['complete'] else ' *'}"


def add_iqm(table, frame: pd.DataFrame, episodes: pd.DataFrame, summary: pd.DataFrame, scale: float, digits: int,
            markdown: Callable[[pd.DataFrame], str], n_boot: int = 2000) -> tuple[pd.DataFrame, list[str]]:
    """(the layout frame with an IQM row or column, the statistics section's lines, its table written by
    ``markdown``). Unchanged for a table that is not cross-task or whose metric is not a success rate."""
    if not getattr(table, "aggregates", False) or table.metric != "success":
        return frame, []
    res = _iqm(table, episodes, summary, n_boot)
    get = (lambda m: None) if res is None else (lambda m: res.loc[m] if m in res.index else None)
    frame = frame.copy()
    if table.methods_on == "cols":
        frame.loc[len(frame)] = {"": IQM_LABEL, **{m: _cell(get(m), scale, digits) for m in table.cols}}
    else:  # ours and the paper's rows alternate; the paper gives no IQM
        frame[IQM_LABEL] = [v for m in table.rows for v in (_cell(get(m), scale, digits), "")]
    if res is None:
        return frame, []
    rows = [{"": m, "IQM [95% CI]": f"{x['iqm'] * scale:.{digits}f} [{x['ci_low'] * scale:.{digits}f}, "
                                    f"{x['ci_high'] * scale:.{digits}f}]", "runs": int(x["n_runs"])}
            for m, x in res.iterrows() if x["n_runs"]]
    return frame, ["", "## Interquartile mean over runs (tries × tasks; 25 % trimmed each end), 95% bootstrap CI "
                       "(episodes resampled within each try)", "", markdown(pd.DataFrame(rows)),
                   f"Performance profile (fraction of runs above each success threshold): `{table.name}_profile.png`."]


def profile_figure(table, episodes: pd.DataFrame, summary: pd.DataFrame, out: Path, title: str,
                   n_boot: int = 2000) -> Path | None:
    """``<out>/<table>_profile.png`` for a cross-task success table with done cells, else None."""
    if not getattr(table, "aggregates", False) or table.metric != "success":
        return None
    from bench.report.aggregate import performance_profile
    from bench.report.figures import profile_chart

    eps, methods, tasks = _by_method(table, episodes, summary)
    if eps.empty:
        return None
    profiles = performance_profile(eps, methods, tasks, value=table.metric, n_boot=n_boot)
    return profile_chart(profiles, Path(out) / f"{table.name}_profile.png", title)
