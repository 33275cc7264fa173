"""The paper's tables as data: which (method, task) fills each cell, the metric, and the paper's own numbers.

A table is a list of `Entry`s, each one cell of the printed table at (row, col), run as one method on one task
(optionally with a guide file and evaluation overrides). `bench.sweep` expands entries into per-try cells and runs
them; `bench.report` renders what the store holds, in this layout, with the paper's numbers beside ours.

Paper numbers are transcribed from the CVPR 2025 paper's tables (success in %, mean and the std over 3 tries;
ghost-state L2 as printed; control frequency in Hz on an RTX 3090). `None` marks a value the paper does not give.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import PurePosixPath

from methods.provenance import REPO

LLM_GUIDE_DIR = REPO / "results" / "llm_guides"  # <task>.py: generated guidance files (the LLM issue writes them)

METRICS = {
    "success": "success rate (%), mean over tries (± std over tries)",
    "ghost_l2": "ghost-state L2 (normalised units), mean over episodes and plans",
    "control_hz": "control frequency (Hz): executed actions per wall second, batch 1, planning included",
}


@dataclass(frozen=True)
class Entry:
    row: str
    col: str
    method: str
    task: str
    paper: tuple[float, float | None] | None = None  # (mean, std) as printed; None: the paper has no number
    guide: str | None = None  # path of a guide file (relative to the repo), for the DexHandDiff family
    eval: tuple[tuple[str, int], ...] = ()  # EvalConfig overrides (name, value), e.g. the efficiency door horizon

    @property
    def eval_overrides(self) -> dict:
        return dict(self.eval)


@dataclass(frozen=True)
class TableSpec:
    name: str
    title: str
    metric: str
    entries: tuple[Entry, ...]
    rows: tuple[str, ...]
    cols: tuple[str, ...]
    average: str | None = None  # "col": add an Average column (per row); "row": an Average row (per column)
    average_label: str = "Average"
    paper_average: dict = field(default_factory=dict)  # row or col label -> the paper's printed average
    ours_row: str | None = None  # for the significance comparison: the label of our method
    methods_on: str = "rows"  # "cols" when the columns are methods (table 2)
    aggregates: bool = False  # a cross-task table: an IQM line and a performance profile (bench.report.cross_task)
    note: str = ""

    def entry(self, row: str, col: str) -> Entry | None:
        for e in self.entries:
            if e.row == row and e.col == col:
                return e
        return None


def _grid(rows: list[tuple[str, str]], cols: list[tuple[str, str]], paper: dict, **kw) -> list[Entry]:
    """rows: (label, method); cols: (label, task); paper: {(row label, col label): (mean, std)}."""
    return [Entry(r, c, m, t, paper.get((r, c)), **kw) for r, m in rows for c, t in cols]


# ----- Table 1: door goal adaptation (trained on open-90 only) -------------------------------------------------
_T1_ROWS = [("Diffuser (goal inpainting)", "diffuser_inpaint"), ("Diffuser (guided sampling)", "diffuser"),
            ("Decision Diffuser", "decision_diffuser"), ("Diffusion Policy", "diffusion_policy"),
            ("DexHandDiff-disc.", "dexhanddiff_disc"), ("DexHandDiff", "dexhanddiff")]
_T1_COLS = [("Open 30°", "door_open30"), ("Open 50°", "door_open50"), ("Open 70°", "door_open70"),
            ("Open 90°", "door_open90"), ("Open 110°", "door_open110"), ("Close", "door_close")]
_T1_PAPER_ROWS = {
    "Diffuser (goal inpainting)": [(16.7, 4.7), (16.7, 12.5), (6.7, 4.7), (56.7, 9.4), (10.0, 8.2), (0.0, None)],
    "Diffuser (guided sampling)": [(10.0, 8.2), (26.7, 17.0), (10.0, 4.7), (63.3, 18.7), (6.7, 9.4), (60.0, 8.2)],
    "Decision Diffuser": [(0.0, None), (3.3, 4.7), (16.7, 4.7), (100.0, 0.0), (30.0, 8.2), (0.0, None)],
    "Diffusion Policy": [(16.7, 4.7), (3.3, 4.7), (13.3, 12.5), (100.0, 0.0), (3.3, 4.7), (0.0, None)],
    "DexHandDiff-disc.": [(46.7, 4.7), (13.3, 9.4), (53.3, 4.7), (20.0, 8.2), (6.7, 4.7), (0.0, None)],
    "DexHandDiff": [(70.0, 8.2), (56.7, 4.7), (53.3, 8.2), (90.0, 8.2), (26.7, 14.1), (58.3, 13.4)],
}
_T1_PAPER = {(r, c[0]): v for r, vals in _T1_PAPER_ROWS.items() for c, v in zip(_T1_COLS, vals)}

TABLE1 = TableSpec(
    "table1", "Door goal adaptation: success (%) of models trained on open-90 only", "success",
    tuple(_grid(_T1_ROWS, _T1_COLS, _T1_PAPER)), tuple(r for r, _ in _T1_ROWS), tuple(c for c, _ in _T1_COLS),
    average="col",
    paper_average={"Diffuser (goal inpainting)": 17.8, "Diffuser (guided sampling)": 29.5, "Decision Diffuser": 25.0,
                   "Diffusion Policy": 22.8, "DexHandDiff-disc.": 23.3, "DexHandDiff": 59.2},
    ours_row="DexHandDiff")

# ----- Table 2: overall, full and half goals --------------------------------------------------------------------
_T2_COLS = [("Diffuser (inpaint)", "diffuser_inpaint"), ("Conditional DP", "cond_dp"), ("DexHandDiff", "dexhanddiff")]
_T2_ROWS = [("Door open 90°", "door_open90", [(56.7, 9.4), (100.0, 0.0), (90.0, 8.2)]),
            ("Door open 30°", "door_open30", [(16.7, 4.7), (16.7, 4.7), (70.0, 8.2)]),
            ("Pen full", "pen_full", [(10.0, 0.0), (80.0, 8.2), (93.3, 4.7)]),
            ("Pen half-side", "pen_half", [(3.3, 4.7), (23.3, 9.4), (40.0, 8.2)]),
            ("Hammer full drive", "hammer_full", [(53.3, 9.4), (76.7, 9.4), (90.0, 8.2)]),
            ("Hammer half drive", "hammer_half", [(23.3, 12.5), (33.3, 4.7), (46.7, 12.5)]),
            ("Relocate full", "relocate_full", [(56.7, 4.7), (96.7, 4.7), (96.7, 4.7)]),
            ("Relocate half-side", "relocate_half", [(53.3, 4.7), (86.7, 12.5), (93.3, 4.7)]),
            ("Block rotate-Z", "block_full", [(36.7, 12.5), (40.0, 8.2), (50.0, 8.2)]),
            ("Block half-side rotate-Z", "block_half", [(30.0, 0.0), (26.7, 4.7), (36.7, 4.7)])]
TABLE2 = TableSpec(
    "table2", "Overall success (%) with goal adaptation", "success",
    tuple(Entry(rl, cl, m, t, paper[j]) for rl, t, paper in _T2_ROWS for j, (cl, m) in enumerate(_T2_COLS)),
    tuple(r for r, _, _ in _T2_ROWS), tuple(c for c, _ in _T2_COLS), average="row",
    paper_average={"Diffuser (inpaint)": 34.0, "Conditional DP": 58.0, "DexHandDiff": 70.7}, ours_row="DexHandDiff",
    methods_on="cols", aggregates=True,
    note="rows are tasks and columns methods, as in the paper")

# ----- Table 3: ghost-state L2 ----------------------------------------------------------------------------------
_T3_COLS = [("Door 30°", "door_open30"), ("Door 70°", "door_open70"), ("Pen half", "pen_half"),
            ("Hammer half", "hammer_half"), ("Relocate half", "relocate_half")]
_T3_PAPER = {"Diffuser": [4.19, 4.03, 5.23, 4.01, 5.48], "DexHandDiff": [2.92, 2.38, 2.76, 2.41, 3.22]}
TABLE3 = TableSpec(
    "table3", "Ghost-state L2 between planned and simulated states (lower is better)", "ghost_l2",
    tuple(_grid([("Diffuser", "diffuser"), ("DexHandDiff", "dexhanddiff")], _T3_COLS,
                {(r, c[0]): (v, None) for r, vals in _T3_PAPER.items() for c, v in zip(_T3_COLS, vals)})),
    ("Diffuser", "DexHandDiff"), tuple(c for c, _ in _T3_COLS),
    note="our L2 is in units of the training data's per-dimension std; the paper does not state its units, so "
         "compare orderings, not magnitudes")

# ----- Table 4: naive vs hand-crafted vs LLM-generated guidance -------------------------------------------------
_T4 = [("Door open 30°", "door_open30", [(0.0, None), (70.0, 8.2), (40.0, 8.2)]),
       ("Pen half-side", "pen_half", [(20.0, 8.2), (40.0, 8.2), (26.7, 4.7)]),
       ("Hammer half drive", "hammer_half", [(20.0, 8.2), (46.7, 12.5), (43.3, 9.4)])]
TABLE4 = TableSpec(
    "table4", "Guidance source: naive goal guide, hand-crafted, LLM-generated (success %)", "success",
    tuple(e for rl, t, p in _T4 for e in (
        Entry(rl, "Naive guide", "naive_guide", t, p[0]),
        Entry(rl, "Human craft", "dexhanddiff", t, p[1]),
        Entry(rl, "LLM gen", "dexhanddiff", t, p[2], guide=f"results/llm_guides/{t}.py"))),
    tuple(r for r, _, _ in _T4), ("Naive guide", "Human craft", "LLM gen"), methods_on="cols",
    note="the LLM column runs results/llm_guides/<task>.py when that file exists (generated by "
         "bench.llm_guidance); otherwise it is shown as not run")

# ----- Ablation -------------------------------------------------------------------------------------------------
_AB_ROWS = [("No-guide", "noguide"), ("Diffuser", "diffuser"), ("Dyn-guide", "dyn_guide"),
            ("Joint S&A", "joint_sa"), ("Dyn+Joint", "dyn_joint"), ("DexHandDiff", "dexhanddiff")]
ABLATION = TableSpec(
    "ablation", "Ablation: door success (%) over open 30/50/70/90", "success",
    tuple(_grid(_AB_ROWS, _T1_COLS[:4], {})), tuple(r for r, _ in _AB_ROWS), tuple(c for c, _ in _T1_COLS[:4]),
    average="col", average_label="Overall SR",
    paper_average={"No-guide": 24.1, "Diffuser": 27.5, "Dyn-guide": 27.5, "Joint S&A": 30.8, "Dyn+Joint": 31.7,
                   "DexHandDiff": 67.5},
    ours_row="DexHandDiff", aggregates=True, note="the paper prints only the overall rate")

# ----- Efficiency -----------------------------------------------------------------------------------------------
_EFF_COLS = [("Door", "door_open90"), ("Pen", "pen_full"), ("Hammer", "hammer_full"), ("Relocate", "relocate_full"),
             ("Block", "block_full")]
_EFF_PAPER = {"Door": 5.04, "Pen": 5.88, "Hammer": 5.86, "Relocate": 5.78, "Block": 6.92}
_EFF_METHODS = [("DexHandDiff", "dexhanddiff"), ("Diffuser", "diffuser"), ("Diffuser (inpaint)", "diffuser_inpaint"),
                ("Decision Diffuser", "decision_diffuser"), ("Diffusion Policy", "diffusion_policy")]
EFFICIENCY = TableSpec(
    "efficiency", "Control frequency (Hz), batch of one environment, planning included", "control_hz",
    tuple(Entry(r, c, m, t, (_EFF_PAPER[c], None) if m == "dexhanddiff" else None,
                eval=(("plan_horizon", 32), ("replan_every", 32)) if c == "Door" else ())
          for r, m in _EFF_METHODS for c, t in _EFF_COLS),
    tuple(r for r, _ in _EFF_METHODS), tuple(c for c, _ in _EFF_COLS),
    note="paper: RTX 3090, receding horizon 8 except the door (32), as here (capped at the preset's train "
         "horizon); ours: the machine named in the provenance. Run it with one worker so cells do not share cores")

# ----- Door success vs goal angle (denser than the paper's six goals) -------------------------------------------
DOOR_ANGLES = tuple(range(20, 131, 10))
DOOR_CURVE = TableSpec(
    "door_curve", "Door success (%) vs goal angle, trained on open-90 only", "success",
    tuple(_grid([("Diffuser", "diffuser"), ("Decision Diffuser", "decision_diffuser"),
                 ("Diffusion Policy", "diffusion_policy"), ("DexHandDiff", "dexhanddiff")],
                [(f"{a}°", f"door_open@{a}") for a in DOOR_ANGLES], {})),
    ("Diffuser", "Decision Diffuser", "Diffusion Policy", "DexHandDiff"), tuple(f"{a}°" for a in DOOR_ANGLES),
    ours_row="DexHandDiff")

TABLES: dict[str, TableSpec] = {t.name: t for t in (TABLE1, TABLE2, TABLE3, TABLE4, ABLATION, EFFICIENCY, DOOR_CURVE)}


NOT_IN_PAPER = "(not in the paper)"


def _with_lines(table: TableSpec, items, entry_for, *, as_cols: bool) -> TableSpec:
    """The table with one line per item, labelled `<item> (not in the paper)`: a column if `as_cols`, else a row.
    At its crossing with each existing line of the other axis, `entry_for(item, like)` gives the (method, task,
    guide, eval) of the new entry, `like` being the table's first entry on that other line; no paper number."""
    import dataclasses

    entries, labels = list(table.entries), []
    for item in items:
        label = f"{item} {NOT_IN_PAPER}"
        labels.append(label)
        for other in (table.rows if as_cols else table.cols):
            like = next(e for e in table.entries if (e.row if as_cols else e.col) == other)
            method, task, guide, ev = entry_for(item, like)
            row, col = (other, label) if as_cols else (label, other)
            entries.append(Entry(row, col, method, task, None, guide, ev))
    if as_cols:
        return dataclasses.replace(table, entries=tuple(entries), cols=table.cols + tuple(labels))
    return dataclasses.replace(table, entries=tuple(entries), rows=table.rows + tuple(labels))


def with_methods(table: TableSpec, methods) -> TableSpec:
    """The table with a row (a column, where columns are methods) for every method id in `methods` it does not list:
    the same tasks and evaluation settings as the table's own entries on that task, no guide file, no paper number.
    This is how `bench.sweep TABLE --methods yours,...` measures a planner of one's own against the paper's."""
    new = [m for m in dict.fromkeys(methods or ()) if all(e.method != m for e in table.entries)]
    if not new:
        return table
    return _with_lines(table, new, lambda m, like: (m, like.task, None, like.eval),
                       as_cols=table.methods_on == "cols")


def with_tasks(table: TableSpec, tasks) -> TableSpec:
    """The table with a column (a row, where columns are methods) for every task id in `tasks` it does not list: each
    of the table's methods on that task with the default evaluation settings and no paper number (a guide file named
    for the entry's task, `<dir>/<task>.py`, becomes the new task's). This is how `bench.sweep TABLE --tasks
    yours,...` measures a task of one's own (docs/tasks.md, "Adding a task"); an unknown id raises
    `bench.tasks.UnknownTaskError`."""
    from bench.tasks import get_task

    new = [t for t in dict.fromkeys(tasks or ()) if all(e.task != t for e in table.entries)]
    if not new:
        return table
    for t in new:
        get_task(t)
    return _with_lines(table, new, lambda t, like: (like.method, t, _guide_for(like.guide, like.task, t), ()),
                       as_cols=table.methods_on != "cols")


def unlisted_tasks(tables, tasks) -> list[str]:
    """The task ids of `tasks` that none of `tables` lists, in their order (what `with_tasks` adds to each)."""
    return [t for t in dict.fromkeys(tasks or ()) if all(e.task != t for table in tables for e in table.entries)]


def _guide_for(guide: str | None, task: str, new_task: str) -> str | None:
    if guide is None or PurePosixPath(guide).stem != task:
        return guide
    return str(PurePosixPath(guide).with_name(f"{new_task}.py"))


class UnknownTableError(ValueError):
    pass


def get_table(name: str) -> TableSpec:
    try:
        return TABLES[name]
    except KeyError:
        raise UnknownTableError(f"unknown table {name!r}; valid tables: {', '.join(TABLES)}") from None


__all__ = ["DOOR_ANGLES", "Entry", "LLM_GUIDE_DIR", "METRICS", "NOT_IN_PAPER", "TABLES", "TableSpec",
           "UnknownTableError", "get_table", "unlisted_tasks", "with_methods", "with_tasks"]
