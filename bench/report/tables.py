"""Render tables from the results store: Markdown, LaTeX, CSV, a bar chart, and the statistics beside them.

    python -m bench.report TABLE [TABLE ...] [--preset P] [--store DIR] [--out DIR] [--data-root DIR]

For each table it writes `<out>/<table>.md`, `.tex`, `.csv` (tidy: one line per cell with mean, std over tries,
bootstrap CI, counts, status and the paper's numbers) and `<table>.png`; the door curve also gets
`door_curve_angles.png`. Ours and the paper's numbers sit in alternating rows of the same layout. A cell is
`done` when all its tries are in the store, `partial (k/n tries)` when some are (its numbers use those tries only),
`not run` when none are, and `skipped` (with the reason in the notes) when it could not be planned (no data, no
guide file). Averages are computed only over done cells and are marked `*` when some are missing.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
from pathlib import Path

import numpy as np
import pandas as pd

SCALE = {"success": 100.0, "ghost_l2": 1.0, "control_hz": 1.0}
DIGITS = {"success": 1, "ghost_l2": 2, "control_hz": 1}


def _atomic_write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _device(rec: dict) -> str:
    m = rec["machine"]
    return (f"{m.get('device_name') or m.get('device')} ({m.get('device')}, {m.get('nproc')} cores, "
            f"{m.get('torch_threads')} torch threads, {rec.get('concurrent_workers', 1)} concurrent workers)")


def collect(table, store, plan) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(episodes frame: one row per stored episode, cells frame: one row per table entry with its status)."""
    eps, cells = [], []
    for e in table.entries:
        ident = (e.method, e.task, e.guide, e.eval)
        keys = plan.entry_cells.get((table.name, e.row, e.col))
        base = {"row": e.row, "col": e.col, "method": e.method, "task": e.task}
        paper_mean, paper_std = (e.paper if e.paper is not None else (None, None))
        if keys is None:
            cells.append({**base, "status": "skipped", "reason": plan.skipped.get(ident, ""), "tries_done": 0,
                          "tries": 0, "paper_mean": paper_mean, "paper_std": paper_std, "control_hz": None,
                          "device": ""})
            continue
        recs = [r for r in (store.get(k) for k in keys) if r is not None]
        hz = [r["timing"].get("control_hz") for r in recs if r.get("timing")]
        devices = sorted({_device(r) for r in recs if r.get("machine")})
        status = "done" if len(recs) == len(keys) else ("not run" if not recs else
                                                         f"partial ({len(recs)}/{len(keys)} tries)")
        cells.append({**base, "status": status, "reason": "", "tries_done": len(recs), "tries": len(keys),
                      "paper_mean": paper_mean, "paper_std": paper_std,
                      "control_hz": float(np.mean(hz)) if hz else None, "device": "; ".join(devices)})
        for r in recs:
            for ep in r["episodes"]:
                g, fq, mc = ep.get("ghost_l2"), ep.get("final_goal_quantity"), ep.get("min_contact_distance")
                eps.append({**base, "try": int(r["try"]), "seed": int(ep["seed"]), "success": bool(ep["success"]),
                            "ghost_l2": float(g) if g is not None else math.nan,
                            "final_goal_quantity": (fq[0] if len(fq) == 1 else json.dumps(fq)) if fq else None,
                            "min_contact_distance": mc})
    cols = ["row", "col", "method", "task", "try", "seed", "success", "ghost_l2", "final_goal_quantity",
            "min_contact_distance"]
    return pd.DataFrame(eps, columns=cols), pd.DataFrame(cells)


def summarise(table, episodes: pd.DataFrame, cells: pd.DataFrame, n_boot: int = 2000) -> pd.DataFrame:
    """One row per entry: status, mean, std, ci_low, ci_high (metric units as printed), counts, paper numbers."""
    from bench.report.stats import cell_ci

    k = SCALE[table.metric]
    out = cells.set_index(["row", "col"]).copy()
    for c in ("mean", "std", "ci_low", "ci_high", "n_tries", "n_episodes"):
        out[c] = np.nan
    if table.metric == "control_hz":
        out["mean"] = out["control_hz"]
    elif len(episodes):
        value = table.metric
        frame = episodes if value == "success" else episodes[episodes[value].notna()]
        if len(frame):
            ci = cell_ci(frame, value=value, n_boot=n_boot)
            for c in ("mean", "std", "ci_low", "ci_high"):
                out.loc[ci.index, c] = ci[c] * k
            for c in ("n_tries", "n_episodes"):
                out.loc[ci.index, c] = ci[c]
    return out.reset_index()


def _fmt(mean, std, digits: int, status: str = "done") -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "—" if status != "skipped" else "skipped"
    s = f"{mean:.{digits}f}"
    if std is not None and not (isinstance(std, float) and math.isnan(std)):
        s += f" ± {std:.{digits}f}"
    if status.startswith("partial"):
        s += " †"
    return s


def _average(summary: pd.DataFrame, by: str, other: str, labels, digits: int, paper: dict) -> tuple[dict, dict]:
    ours, theirs = {}, {}
    for lab in labels:
        part = summary[summary[by] == lab]
        vals = part.loc[part["status"] == "done", "mean"].dropna()
        if len(vals):
            mark = "" if len(vals) == len(part) else " *"
            ours[lab] = f"{vals.mean():.{digits}f}{mark}"
        else:
            ours[lab] = "—"
        theirs[lab] = f"{paper[lab]:.{digits}f}" if lab in paper else ""
    return ours, theirs


def layout(table, summary: pd.DataFrame) -> pd.DataFrame:
    """The paper's layout, ours and the paper's numbers in alternating rows (strings)."""
    digits = DIGITS[table.metric]
    cols = list(table.cols)
    idx = summary.set_index(["row", "col"])
    rows = []
    for r in table.rows:
        ours, paper = {"": r}, {"": f"{r} (paper)"}
        for c in cols:
            if (r, c) not in idx.index:
                ours[c], paper[c] = "", ""
                continue
            x = idx.loc[(r, c)]
            ours[c] = _fmt(x["mean"], x["std"], digits, x["status"])
            paper[c] = _fmt(x["paper_mean"], x["paper_std"], digits) if pd.notna(x["paper_mean"]) else "n/a"
        rows += [ours, paper]
    frame = pd.DataFrame(rows, columns=[""] + cols)
    if table.average == "col":
        ours, theirs = _average(summary, "row", "col", table.rows, digits, table.paper_average)
        frame[table.average_label] = [v for r in table.rows for v in (ours[r], theirs[r])]
    elif table.average == "row":
        ours, theirs = _average(summary, "col", "row", table.cols, digits, table.paper_average)
        frame.loc[len(frame)] = {"": table.average_label, **ours}
        frame.loc[len(frame)] = {"": f"{table.average_label} (paper)", **theirs}
    return frame


def markdown(frame: pd.DataFrame) -> str:
    cols = [str(c) for c in frame.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in frame.iterrows():
        lines.append("| " + " | ".join("" if pd.isna(v) else str(v) for v in row.values) + " |")
    return "\n".join(lines) + "\n"


def _significance(table, episodes: pd.DataFrame) -> pd.DataFrame | None:
    from bench.report.stats import comparison_table

    if table.ours_row is None or table.metric != "success" or episodes.empty:
        return None
    goals = list(table.cols)
    if table.methods_on == "cols":  # compare columns (methods) over rows (tasks)
        episodes = episodes.rename(columns={"row": "col", "col": "row"})
        goals = list(table.rows)
    if table.ours_row not in set(episodes["row"]):
        return None
    return comparison_table(episodes, table.ours_row, goals)


def _train_compute_s(run_dir: Path) -> float | None:
    """Training compute over every (resumed) invocation: the sum of log_every / steps_per_s of the last logged
    record of each step (a resumed run repeats the steps after its checkpoint; they are counted once)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return None
    rows = {}
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict) and r.get("steps_per_s") and "step" in r:
            rows[int(r["step"])] = float(r["steps_per_s"])
    steps = sorted(rows)
    return float(sum((b - a) / rows[b] for a, b in zip([0] + steps, steps))) if steps else None


def _models(recs: list[tuple], store=None) -> dict:
    """Per model behind the table's stored cells ((entry, record) pairs): what it is, its training steps and
    compute, where it lives. Read from the model's run folder and kept in ``<store>/models/<key>.json``, so the
    provenance survives the checkpoints (a committed store rendered on another machine still has it)."""
    out: dict = {}
    for e, r in recs:
        key = r.get("model_key")
        if not key or key in out:
            continue
        run_dir = Path((r.get("train") or {}).get("run_dir") or "")
        kept = None if store is None else store.root / "models" / f"{key}.json"
        marker = {}
        if (run_dir / "TRAINED.json").is_file():
            try:
                marker = json.loads((run_dir / "TRAINED.json").read_text())
            except ValueError:
                marker = {}
        if not marker and kept is not None and kept.is_file():
            try:
                out[key] = json.loads(kept.read_text())
                continue
            except ValueError:
                pass  # unreadable: describe the model from the cell alone
        meta = marker.get("meta") or {}
        out[key] = {
            "trained_for": f"{r.get('method', e.method)} on {r.get('task', e.task)}",
            "planner_family": meta.get("method_id"),
            "steps": marker.get("step"), "finished_utc": marker.get("finished_utc"),
            "train_compute_s": _train_compute_s(run_dir), "dataset": r.get("dataset"),
            "machine": r.get("machine"), "run_dir": str(run_dir)}
        if marker and kept is not None:
            kept.parent.mkdir(parents=True, exist_ok=True)
            _atomic_write(kept, json.dumps(out[key], indent=1, default=str))
    return out


def _invocation() -> str | None:
    """This process's command line as `python -m MODULE ARGS` (``python -m`` puts the file's path in argv[0])."""
    if not sys.argv or not sys.argv[0]:
        return None
    prog = Path(sys.argv[0]).resolve()
    try:
        parts = prog.relative_to(Path(__file__).resolve().parents[2]).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] in ("__main__", "__init__") else parts)
    except ValueError:
        return " ".join(map(shlex.quote, sys.argv))
    return " ".join(["python", "-m", module, *map(shlex.quote, sys.argv[1:])])


def _provenance(table, preset, store, summary, plan) -> dict:
    import datetime as _dt

    from methods.provenance import git_commit, machine, versions

    pairs = [(e, r) for e in table.entries for r in (store.get(k) for k in plan.entry_cells.get(
        (table.name, e.row, e.col)) or ()) if r is not None]
    recs = [r for _, r in pairs]
    commits = sorted({f"{r['git'].get('commit')}{' (dirty)' if r['git'].get('dirty') else ''}"
                      for r in recs if r.get("git")})
    cell_s = [float((r.get("wall_s") or {}).get("cell") or 0.0) for r in recs]
    return {"table": table.name, "preset": preset.as_dict(), "store": str(store.root),
            "rendered_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "command_line": _invocation(),
            "cells": {s: int(n) for s, n in summary["status"].value_counts().items()},
            "cell_commits": commits, "eval_wall_s_total": float(sum(cell_s)),
            "models": _models(pairs, store),
            "render_git": git_commit(), "render_machine": machine("cpu"), "versions": versions(),
            "datasets_from_store": list(plan.notes),
            "note": "per-cell provenance (commit, machine, wall time, seeds) is in each store record; "
                    f"per-episode records are in {table.name}.episodes.csv"}


def render_table(table, preset, store, out: Path, plan, n_boot: int = 2000) -> list[Path]:
    from bench.report.cross_task import add_iqm, profile_figure
    from bench.report.figures import bar_chart, goal_curve
    from bench.tables import METRICS

    out = Path(out)
    episodes, cells = collect(table, store, plan)
    summary = summarise(table, episodes, cells, n_boot=n_boot)
    frame = layout(table, summary)
    done = int((summary["status"] == "done").sum())
    header = [f"# {table.name}: {table.title}", "",
              f"Preset `{preset.name}` ({preset.description}). Metric: {METRICS[table.metric]}. "
              f"{done}/{len(summary)} cells done. Rows `(paper)` are the paper's numbers.", ""]
    devices = sorted({d for d in summary["device"].dropna() if d})
    if devices:
        header += ["Measured on: " + "; ".join(devices) + ".", ""]
    if preset.name == "smoke":
        header += ["**Smoke scale: a mechanics check with tiny, barely trained models. These numbers are not "
                   "comparable to the paper's.**", ""]
    notes = ["", "- — not run; † partial (not all tries in the store); * average over the cells done so far."]
    if table.note:
        notes.append(f"- Note: {table.note}.")
    skipped = summary[summary["status"] == "skipped"].drop_duplicates(["method", "task"])
    for reason, part in skipped.groupby("reason", sort=True):
        which = ", ".join(f"{m} on {t}" for m, t in zip(part["method"], part["task"]))
        notes.append(f"- Skipped {which}: {reason}")
    notes += [f"- {n}." for n in plan.notes]
    corrupt = store.unreadable(sorted({k for e in table.entries
                                       for k in plan.entry_cells.get((table.name, e.row, e.col)) or ()}))
    if corrupt:
        names = ", ".join(f"`{p}`" for p in dict.fromkeys(corrupt))
        notes.append(f"- {len(set(corrupt))} stored cell file(s) do not parse and count as not run (a sweep redoes "
                     f"them): {names}.")
        print(f"warning: {table.name}: {len(set(corrupt))} stored cell file(s) do not parse and count as not run: "
              f"{names}", file=sys.stderr)
    stats = []
    if table.metric != "control_hz" and summary["ci_low"].notna().any():
        d = DIGITS[table.metric]
        idx = summary.set_index(["row", "col"])
        grid = []
        for r in table.rows:
            line = {"": r}
            for c in table.cols:
                x = idx.loc[(r, c)] if (r, c) in idx.index else None
                line[c] = "" if x is None or pd.isna(x["ci_low"]) else f"[{x['ci_low']:.{d}f}, {x['ci_high']:.{d}f}]"
            grid.append(line)
        stats += ["", "## 95% bootstrap confidence intervals (episodes resampled within each try)", "",
                  markdown(pd.DataFrame(grid, columns=[""] + list(table.cols)))]
    frame, iqm_lines = add_iqm(table, frame, episodes, summary, SCALE[table.metric], DIGITS[table.metric], markdown,
                               n_boot=n_boot)
    stats += iqm_lines
    sig = _significance(table, episodes)
    if sig is not None and len(sig):
        rows = [{"vs": other, f"P({table.ours_row} > row) [95% CI]":
                 f"{x['p_improve']:.2f} [{x['p_ci_low']:.2f}, {x['p_ci_high']:.2f}]",
                 "difference, points [95% CI]": f"{100 * x['diff']:+.1f} [{100 * x['diff_ci_low']:+.1f}, "
                                                f"{100 * x['diff_ci_high']:+.1f}]",
                 "real?": "yes" if x["significant"] else "no", "goals": int(x["n_cols"])}
                for other, x in sig.iterrows()]
        stats += ["", f"## Is {table.ours_row} better? Probability of improvement and mean difference "
                      "(stratified bootstrap; 'real' when the difference's CI excludes 0)", "",
                  markdown(pd.DataFrame(rows))]
    md = "\n".join(header) + "\n" + markdown(frame) + "\n".join(notes) + "\n" + "\n".join(stats)
    paths = [_atomic_write(out / f"{table.name}.md", md)]
    try:
        tex = frame.to_latex(index=False, escape=True, caption=f"{table.title} (preset {preset.name})",
                             label=f"tab:{table.name}")
    except ImportError:  # pandas' LaTeX writer needs jinja2
        tex = None
    if tex is not None:
        paths.append(_atomic_write(out / f"{table.name}.tex", tex))
    csv = summary.drop(columns=["control_hz"]).assign(table=table.name, metric=table.metric, preset=preset.name)
    paths.append(_atomic_write(out / f"{table.name}.csv", csv.to_csv(index=False)))
    paths.append(_atomic_write(out / f"{table.name}.episodes.csv", episodes.to_csv(index=False)))
    paths.append(_atomic_write(out / f"{table.name}.provenance.json", json.dumps(
        _provenance(table, preset, store, summary, plan), indent=1, default=str)))
    plotted = summary.dropna(subset=["mean"]).set_index(["row", "col"])[["mean", "std"]]
    paper = summary.dropna(subset=["paper_mean"]).set_index(["row", "col"])[["paper_mean"]].rename(
        columns={"paper_mean": "mean"})
    ylabel = {"success": "success (%)", "ghost_l2": "ghost-state L2", "control_hz": "control frequency (Hz)"}
    paths.append(bar_chart(plotted, out / f"{table.name}.png", f"{table.name} ({preset.name})",
                           ylabel=ylabel[table.metric], paper=paper if len(paper) else None))
    profile = profile_figure(table, episodes, summary, out, f"{table.name}: performance profile ({preset.name})",
                             n_boot=n_boot)
    paths += [profile] if profile is not None else []
    if table.name == "door_curve" and len(episodes):
        fr = episodes.assign(angle_deg=[float(t.split("@")[1]) for t in episodes["task"]])  # door_open@<deg>
        paths.append(goal_curve(fr.assign(method=fr["row"]), out / "door_curve_angles.png",
                                f"door success vs goal angle ({preset.name})"))
    return paths


def render_tables(tables, preset, store, out, *, data_source="auto", data_root=None, device="cpu", plan=None,
                  n_boot: int = 2000) -> list[Path]:
    from bench.cells import plan_sweep

    if plan is None:
        plan = plan_sweep(tables, preset, data_source=data_source, data_root=data_root, device=device,
                          recorded_datasets=store.dataset_identities)
    paths = []
    for t in tables:
        paths += render_table(t, preset, store, out, plan, n_boot=n_boot)
    return paths


def main(argv=None) -> int:
    from methods.provenance import dexbench_home
    from bench.presets import UnknownPresetError, get_preset
    from bench.store import Store
    from bench.tables import UnknownTableError, get_table, unlisted_tasks, with_tasks
    from bench.tasks import UnknownTaskError

    p = argparse.ArgumentParser(prog="python -m bench.report", description="render tables from the store")
    p.add_argument("tables", nargs="+")
    p.add_argument("--preset", default="smoke")
    p.add_argument("--store", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--data-root", default=None)
    p.add_argument("--data-source", default="auto")
    p.add_argument("--device", default="cpu")
    p.add_argument("--methods", default=None, help="comma-separated method ids: only these entries (as bench.sweep)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids: only these entries")
    a = p.parse_args(argv)
    try:
        from bench.cells import restrict

        methods = list(dict.fromkeys(a.methods.split(","))) if a.methods else None
        tasks = list(dict.fromkeys(a.tasks.split(","))) if a.tasks else None
        tables = [get_table(t) for t in a.tables]
        tables = [restrict(with_tasks(t, unlisted_tasks(tables, tasks)), methods, tasks) for t in tables]
        preset = get_preset(a.preset)
    except (UnknownTableError, UnknownPresetError, UnknownTaskError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    store = Store(a.store or dexbench_home() / "store")
    out = Path(a.out) if a.out else Path(__file__).resolve().parents[2] / "results" / preset.name
    for path in render_tables(tables, preset, store, out, data_source=a.data_source, data_root=a.data_root,
                              device=a.device):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
