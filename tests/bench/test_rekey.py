"""bench.rekey: cells keyed by a generated set's content hash move to its recipe key, and nothing else moves."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from bench.sweep.store import Store, cell_key
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()


@pytest.mark.skipif(not (DAPG_DIR / "policies").is_dir(), reason=f"hand_dapg files not at {DAPG_DIR}")
def test_rekey_moves_proven_cells_once(tmp_path):
    from bench.data import dataset_digest
    from bench.presets import get_preset
    from bench.problem import planning_problem
    from bench.rekey import rekey_store
    from bench.sweep import cell_preset_spec, model_identity
    from bench.tasks import get_task
    from data_collection import adroit
    from methods import registry
    from methods.planner import checkpoint_meta

    root = tmp_path / "data"
    adroit.build_dapg("door", episodes=3, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=3,
                      progress=False)
    data_dir = root / "dexbench/door/dapg-expert-v0/data"
    content_hash = dataset_digest(data_dir, content=True)  # what keys were built from before the recipe identity
    preset, task = get_preset("smoke"), get_task("door_open90")
    new_model, config = model_identity("diffuser", task, preset, "dapg", root, {})
    entry = registry.get_method("diffuser").resolve(planning_problem(task, max_episode_steps=24))
    old_model = checkpoint_meta(entry.planner_class(), config, "dexbench/door/dapg-expert-v0", content_hash,
                                preset.key()).key()
    assert old_model != new_model

    store = Store(tmp_path / "store")
    spec = {"method": "diffuser", "task": "door_open90", "try": 0, "preset": cell_preset_spec(preset),
            "model_key": old_model, "sampling": {}}
    data = {"id": "dexbench/door/dapg-expert-v0", "hash": content_hash, "episodes": 3}
    store.put(cell_key(spec), {"spec": spec, "dataset": data, "summary": {"success": 0.5}})
    stale = {**spec, "try": 1, "model_key": "0123456789abcdef"}  # a model key today's config does not give
    store.put(cell_key(stale), {"spec": stale, "dataset": data, "summary": {"success": 0.0}})

    counts = rekey_store(store.root, "dapg", root)
    assert counts == {"moved": 1, "config changed since (left alone)": 1}
    moved = store.get(cell_key({**spec, "model_key": new_model}))
    assert moved["summary"] == {"success": 0.5} and moved["dataset"]["content_hash"] == content_hash
    assert moved["rekeyed"]["from_key"] == cell_key(spec) and not store.has(cell_key(spec))
    assert store.has(cell_key(stale))
    assert rekey_store(store.root, "dapg", root) == {"already current": 1, "config changed since (left alone)": 1}
