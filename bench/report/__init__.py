"""Results as the paper shows them. `tables` renders a table from the results store (Markdown, LaTeX, CSV and a
bar chart, with bootstrap intervals: `python -m bench.report`); `stats` and `figures` are its statistics and
plots; `render` films an episode beside its plan's ghost states (`python -m bench.report.render`), with `film`
and `ghost`; `episodes`, `block_rotation` and `relocate_ball` are per-task reports of stored episodes."""
from bench.report.tables import collect, main, render_table, render_tables  # noqa: F401

__all__ = ["collect", "main", "render_table", "render_tables"]
