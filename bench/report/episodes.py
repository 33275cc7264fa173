"""Episodes of stored cells and `bench.run` records, grouped per method, model and split, for the per-task reports
(`block_rotation`, `relocate_ball`), and the command line those reports share."""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from bench.store import Store
from bench.tasks import get_task


def cells_by_method(store: Store, task_id: str, methods=None) -> dict[str, list[dict]]:
    """Episodes of every stored cell of `task_id`, per (method, model key, evaluation split)."""
    out: dict[str, list[dict]] = defaultdict(list)
    for key in store.keys():
        rec = store.get(key)
        if rec is None or rec.get("task") != task_id or (methods and rec.get("method") not in methods):
            continue
        split = rec.get("eval_config", {}).get("split", "test")
        out[f"{rec['method']} ({rec['model_key']}, {split} split)"].extend(rec["episodes"])
    return dict(sorted(out.items()))


def records_by_method(paths, task_id: str, methods=None) -> dict[str, list[dict]]:
    """Episodes of `bench.run` record files (e.g. an in-distribution control, which no sweep stores), grouped as
    `cells_by_method` groups stored cells."""
    out: dict[str, list[dict]] = defaultdict(list)
    for path in paths:
        try:
            rec = json.loads(Path(path).read_text())
            if rec.get("task") != task_id or (methods and rec.get("method") not in methods):
                continue
            name = f"{rec['method']} ({rec['checkpoint']['key']}, {rec['eval_config'].get('split', 'test')} split)"
            out[name].extend(rec["episodes"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise SystemExit(f"error: {path} is not a bench.run record ({type(e).__name__}: {e})") from None
    return dict(sorted(out.items()))


def episode_groups(a, task_id: str) -> dict[str, list[dict]]:
    methods = a.methods.split(",") if a.methods else None
    groups = cells_by_method(Store(a.store), task_id, methods) if a.store else {}
    return {**groups, **records_by_method(a.records or [], task_id, methods)}


def add_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", default=None, help="a sweep store: every cell of the task")
    p.add_argument("--records", nargs="*", default=None, metavar="FILE", help="bench.run record files (JSON)")
    p.add_argument("--methods", default=None, help="comma-separated method ids (default: every one found)")


def report_main(prog: str, doc: str, task_ids: list[str], summarise, argv=None) -> int:
    """Parse `--task`, `--store`, `--records` and `--methods`, and print `summarise(task, episodes)` per group as
    JSON; exit 2 when nothing of the task is found."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    p.add_argument("--task", default=task_ids[0], choices=task_ids)
    add_source_args(p)
    a = p.parse_args(argv)
    task = get_task(a.task)
    groups = episode_groups(a, a.task)
    if not groups:
        print(f"error: no {a.task} cells in {a.store or 'no store'} or {len(a.records or [])} record files",
              file=sys.stderr)
        return 2
    print(json.dumps({name: summarise(task, eps) for name, eps in groups.items()}, indent=1))
    return 0
