"""Learning-curve figure of one or more block-expert runs: evaluation success vs env steps and vs wall hours.

    python -m data_collection.block curve RUN_DIR [RUN_DIR ...] [--out results/block_expert/learning_curve.png]

Each run folder needs `eval.jsonl` (and `run.json` for its label); the training success of the last 100 episodes
(`curve.jsonl`) is drawn thin beside the deterministic evaluation.
"""
from __future__ import annotations

import json
import os
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def plot_runs(run_dirs, out, target: float = 0.8, collect_bar: float = 0.6) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.6))
    FigureCanvasAgg(fig)
    ax_steps, ax_wall = fig.subplots(1, 2, sharey=True)
    for run in map(Path, run_dirs):
        evals = _rows(run / "eval.jsonl")
        if not evals:
            raise FileNotFoundError(f"{run}: no eval.jsonl (not a block training run folder?)")
        label = run.name  # folder names are unique; several folders of one config continue each other
        steps = [e["steps"] for e in evals]
        succ = [e["success"] for e in evals]
        hours = [e["wall_s"] / 3600 for e in evals]
        line, = ax_steps.plot(steps, succ, marker="o", markersize=4, label=label)
        ax_wall.plot(hours, succ, marker="o", markersize=4, color=line.get_color())
        curve = _rows(run / "curve.jsonl")
        if curve:
            ax_steps.plot([c["steps"] for c in curve], [c["train_success_last100"] or 0 for c in curve],
                          color=line.get_color(), alpha=0.35, linewidth=1)
    for ax in (ax_steps, ax_wall):
        ax.axhline(target, color="grey", linestyle="--", linewidth=1)
        ax.axhline(collect_bar, color="grey", linestyle=":", linewidth=1)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    ax_steps.set_xlabel("env steps")
    ax_wall.set_xlabel("wall time (hours, this machine)")
    ax_steps.set_ylabel("deterministic success")
    ax_steps.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"TQC+HER on HandManipulateBlockRotateZ-v1: evaluation on 100 seeded episodes (dots), training "
                 f"success of the last 100 episodes (thin)\ndashed: the {target} expert bar; dotted: the "
                 f"{collect_bar} collection bar. A later folder of a config holds the earlier folders' history too",
                 fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, out)
    return out
