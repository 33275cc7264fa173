"""Carry a results store and the shipped models over to the recipe identity of generated datasets.

Model keys (and so cell keys) include the training set's `dataset_hash`. It used to hash a regenerated set's
content, which differs between CPUs (`bench.data`), so a store committed on one machine was not found on the next.
A generated set is now identified by its recipe. This rewrites what was keyed by content: a stored cell is moved to
the key it has under the new identity, once it is proven to be the same experiment (its recorded model key is
recomputed exactly from today's method config, preset and the recorded content hash), and keeps that content hash
in its record (`dataset.content_hash`). A shipped model folder is renamed to its new key likewise. Records that do
not prove out are left where they are and counted. Running it again changes nothing.

    python -m bench.rekey --store results/cpu/store --data-source dapg [--models results/cpu/models] [--dry-run]
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from collections import Counter
from pathlib import Path

from bench.sweep.store import Store, _canonical, cell_key


def _utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _new_identity(task, data_source, data_root, cache):
    from bench.data import dataset_identity

    k = (task.train_data, task.split.name if task.split else None)
    if k not in cache:
        cache[k] = dataset_identity(task, data_source, data_root)
    return cache[k]


def rekey_store(store_root, data_source: str = "auto", data_root=None, dry_run: bool = False) -> Counter:
    from bench.presets import get_preset
    from bench.problem import planning_problem
    from bench.sweep.plan import cell_preset_spec
    from bench.tasks import get_task
    from methods import registry
    from methods.planner import checkpoint_meta

    store, cache, counts = Store(store_root), {}, Counter()
    for key in store.keys():
        rec = store.get(key)
        if rec is None:
            counts["unreadable (left alone)"] += 1
            continue
        spec, data = rec["spec"], rec.get("dataset") or {}
        preset = get_preset(spec["preset"]["name"])
        if _canonical(cell_preset_spec(preset)) != _canonical(spec["preset"]):
            counts["preset changed since (left alone)"] += 1
            continue
        task = get_task(spec["task"])
        dataset_id, new_hash = _new_identity(task, data_source, data_root, cache)
        if data.get("id") != dataset_id:
            counts["other dataset (left alone)"] += 1
            continue
        problem = planning_problem(task, max_episode_steps=preset.protocol.max_episode_steps)
        entry = registry.get_method(spec["method"]).resolve(problem)
        config = entry.make_config(defaults=preset.planner)
        cls = entry.planner_class()
        if checkpoint_meta(cls, config, dataset_id, new_hash, preset.key()).key() == spec["model_key"]:
            counts["already current"] += 1
            continue
        old_hash = data.get("hash")
        if checkpoint_meta(cls, config, dataset_id, old_hash, preset.key()).key() != spec["model_key"]:
            counts["config changed since (left alone)"] += 1
            continue
        new_model = checkpoint_meta(cls, config, dataset_id, new_hash, preset.key()).key()
        new_spec = {**spec, "model_key": new_model}
        new_key = cell_key(new_spec)
        if store.has(new_key):
            counts["already stored under the new key (old file left)"] += 1
            continue
        counts["moved"] += 1
        if dry_run:
            continue
        store.put(new_key, {**rec, "spec": new_spec, "model_key": new_model,
                            "dataset": {**data, "hash": new_hash, "content_hash": old_hash},
                            "rekeyed": {"from_key": key, "from_model_key": spec["model_key"], "utc": _utc()}})
        store.path(key).unlink()
    return counts


def rekey_models(models_root, data_source: str = "auto", data_root=None, dry_run: bool = False) -> Counter:
    """Rename shipped model folders (`bench.shipped`) keyed by a content hash to their recipe key."""
    from bench.data import DataError, dataset_identity
    from bench.tasks import TASK_IDS, get_task
    from methods.checkpoint import checkpoint_key

    counts = Counter()
    for d in sorted(p for p in Path(models_root).glob("*") if (p / "config.json").is_file()):
        cfg = json.loads((d / "config.json").read_text())
        summary = json.loads((d / "summary.json").read_text())
        prov = json.loads((d / "provenance.json").read_text())
        # the identity of this dataset id (with its split, if any): any task of the family that trains on it
        idents = set()
        for tid in TASK_IDS:
            if get_task(tid).train_data == prov.get("task_family"):
                try:
                    idents.add(dataset_identity(get_task(tid), data_source, data_root))
                except DataError:
                    pass
        hits = [i for i in idents if i[0] == cfg["dataset_id"]]
        if not hits:
            counts["dataset not here (left alone)"] += 1
            continue
        dataset_id, new_hash = hits[0]
        old_hash = cfg["dataset_hash"]
        args = (cfg["method_id"], cfg["method_config"], cfg["dataset_id"])
        new_key = checkpoint_key(*args, new_hash, cfg["preset"])
        if d.name == new_key:
            counts["already current"] += 1
            continue
        if cfg["dataset_id"] != dataset_id or checkpoint_key(*args, old_hash, cfg["preset"]) != d.name:
            counts["key does not recompute (left alone)"] += 1
            continue
        counts["renamed"] += 1
        if dry_run:
            continue
        cfg.update(key=new_key, dataset_hash=new_hash)
        summary.update(dataset_hash=new_hash)
        prov["rekeyed"] = {"from_key": d.name, "dataset_content_hash": old_hash, "utc": _utc()}
        for name, obj in (("config.json", cfg), ("summary.json", summary), ("provenance.json", prov)):
            (d / name).write_text(json.dumps(obj, indent=1) + "\n")
        d.rename(d.with_name(new_key))
    return counts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.rekey", description=__doc__.split("\n\n")[0])
    p.add_argument("--store", default=None)
    p.add_argument("--models", default=None, help="a shipped-models folder, e.g. results/cpu/models")
    p.add_argument("--data-source", default="auto")
    p.add_argument("--data-root", default=None)
    p.add_argument("--dry-run", action="store_true")
    a = p.parse_args(argv)
    if a.store is None and a.models is None:
        p.error("give --store and/or --models")
    if a.store:
        print(f"store {a.store}: {dict(rekey_store(a.store, a.data_source, a.data_root, a.dry_run))}")
    if a.models:
        print(f"models {a.models}: {dict(rekey_models(a.models, a.data_source, a.data_root, a.dry_run))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
