"""What a refactor must leave unchanged, as one JSON: every table's cell keys and model keys at every preset
(keyed by the datasets the committed stores name, so no data is needed), and the sha256 of each table file the
report renders from the committed cpu store. Take it before and after a change and diff the two files:
    python scripts/behaviour_snapshot.py --out /tmp/before.json   (change ...)   python scripts/behaviour_snapshot.py --out /tmp/after.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
NO_DATA = "/nonexistent/dexbench-data"  # a fixed absent data root: keys come from the store, messages stay equal


def keys_snapshot(store_dir: Path) -> dict:
    from bench.presets import PRESETS
    from bench.cells import plan_sweep
    from bench.store import Store
    from bench.tables import TABLES

    recorded = Store(store_dir).dataset_identities
    out = {}
    for pname, preset in PRESETS.items():
        for tname, table in TABLES.items():
            plan = plan_sweep([table], preset, data_source="dapg", data_root=Path(NO_DATA),
                              recorded_datasets=recorded)
            out[f"{pname}/{tname}"] = {
                "cells": {f"{r}|{c}": keys for (_, r, c), keys in sorted(plan.entry_cells.items())},
                "models": sorted(plan.model_of),
                "skipped": sorted(f"{k}: {v}" for k, v in plan.skipped.items()),
            }
    return out


def render_snapshot(store_dir: Path) -> dict:
    from bench.report.tables import main as report_main

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for t in ("table1", "table2", "table3", "table4", "ablation", "efficiency"):
            report_main([t, "--preset", "cpu", "--store", str(store_dir), "--out", tmp, "--data-source", "dapg",
                         "--data-root", NO_DATA])
        for f in sorted(Path(tmp).iterdir()):
            if f.is_file() and f.suffix in (".md", ".csv", ".tex"):
                out[f.name] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", default=str(REPO / "results" / "cpu" / "store"))
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    store = Path(a.store)
    snap = {"keys": keys_snapshot(store), "rendered": render_snapshot(store)}
    Path(a.out).write_text(json.dumps(snap, indent=1, sort_keys=True))
    n = sum(len(v["cells"]) for v in snap["keys"].values())
    print(f"{a.out}: {len(snap['keys'])} preset/table plans, {n} entries, {len(snap['rendered'])} rendered files")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
