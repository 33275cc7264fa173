"""Results as the paper shows them. `tables` renders a table from the results store (Markdown, LaTeX, CSV and a
bar chart, with bootstrap intervals: `python -m bench.report`) from the cells the store holds (`bench.store`,
keyed by `bench.cells`; the report never imports the sweep); `stats` and `figures` are its statistics and plots;
`film` films an episode beside its plan's ghost states (`python -m bench.report.film`, also run by its former
name `bench.report.render`), with `video` (frames and the files they are written to) and `ghost`; `episodes`,
`block_rotation` and `relocate_ball` are per-task reports of stored episodes."""
from bench.report.tables import collect, main, render_table, render_tables  # noqa: F401

__all__ = ["collect", "main", "render_table", "render_tables"]
