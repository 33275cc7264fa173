"""bench.data: training episodes from tiny DAPG-built door / relocate sets; identity; clear errors."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from bench.data import DIGEST_CACHE, DataError, state_scale, training_episodes
from bench.tasks import get_task
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()
needs_dapg = pytest.mark.skipif(not (DAPG_DIR / "policies").is_dir(), reason=f"hand_dapg files not at {DAPG_DIR}")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from data_collection import adroit

    root = tmp_path_factory.mktemp("bench_data")
    for task in ("door", "relocate"):
        adroit.build_dapg(task, episodes=8, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=8,
                          progress=False)
    return root


@needs_dapg
def test_door_episodes(root):
    b = training_episodes("door_open30", root=root)
    assert len(b) == 8 and b.dataset_id == "dexbench/door/dapg-expert-v0"
    assert all(o.shape == (201, 39) and o.dtype == np.float32 for o in b.observations)
    assert all(a.shape == (200, 28) and a.dtype == np.float32 for a in b.actions)
    # door data is labelled with the goal it pursued (open 90 deg), whatever door task trains on it
    assert all(np.allclose(g, [np.pi / 2], atol=1e-3) for g in b.goals)
    b2 = training_episodes("door_close", root=root)
    assert b2.dataset_id == b.dataset_id and b2.dataset_hash == b.dataset_hash  # one model serves all door tasks
    assert len(b.dataset_hash) == 16
    assert training_episodes("door_open90", root=root, source="dapg").dataset_hash == b.dataset_hash
    cut = training_episodes("door_open90", root=root, max_episodes=3)
    assert len(cut) == 3 and cut.dataset_id.endswith("[:3]") and cut.dataset_hash != b.dataset_hash
    scale = state_scale(b)
    assert scale.shape == (39,) and (scale > 0).all()


@needs_dapg
def test_relocate_half_keeps_right_side_targets(root):
    full = training_episodes("relocate_full", root=root)
    half = training_episodes("relocate_half", root=root)
    assert len(full) == 8 and 0 < len(half) < 8
    assert all(g[0] > 0 for g in half.goals), "only right-half (x > 0) targets train relocate_half"
    assert sum(g[0] > 0 for g in full.goals) == len(half)
    assert half.dataset_id == full.dataset_id + "#relocate_target_x" and half.dataset_hash != full.dataset_hash
    assert all(o.shape[1] == 39 and a.shape[1] == 30 for o, a in zip(half.observations, half.actions))


def test_missing_dataset_says_how_to_build_it(tmp_path):
    with pytest.raises(DataError) as e:
        training_episodes("hammer_full", root=tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and "python -m data_collection.adroit --task hammer --source dapg" in msg
    assert str(tmp_path) in msg
    with pytest.raises(DataError, match="--task pen --source dapg"):
        training_episodes("pen_full", source="dapg", root=tmp_path)
    with pytest.raises(DataError, match="block-rotate-z"):
        training_episodes("block_full", root=tmp_path)


@needs_dapg
def test_dimension_mismatch_names_dataset_and_expectation(root, monkeypatch):
    task = get_task("door_open90")
    wrong = dataclasses.replace(task, layout=dataclasses.replace(task.layout, obs_dim=41))
    with pytest.raises(DataError, match=r"dexbench/door/dapg-expert-v0 .*\(T\+1, 41\)"):
        training_episodes(wrong, root=root)
    import bench.data as data

    monkeypatch.setattr(data, "_expected_action_dim", lambda t: 30)
    with pytest.raises(DataError, match=r"actions of shape \(200, 28\), expected \(T, 30\)"):
        training_episodes(task, root=root)


@needs_dapg
def test_empty_after_filter(root, monkeypatch):
    from bench.tasks.base import HalfSplit

    task = get_task("relocate_half")
    never = HalfSplit(name="never", quantity="x", value=lambda g: -1.0)
    with pytest.raises(DataError, match="no training episodes .* after the never filter"):
        training_episodes(dataclasses.replace(task, split=never), root=root)


@needs_dapg
def test_loads_are_cached_per_file_and_selection(root):
    import bench.data as data

    data._CACHE.clear()
    a = training_episodes("door_open30", root=root)
    b = training_episodes("door_close", root=root)  # same file, same labels: served from the cache
    assert len(data._CACHE) == 1 and b.observations[0] is a.observations[0] and b.dataset_hash == a.dataset_hash
    b.observations.pop()  # callers get their own lists
    assert len(training_episodes("door_open90", root=root)) == 8
    cut = training_episodes("door_open90", root=root, max_episodes=3)
    assert len(cut) == 3 and len(data._CACHE) == 2
    f = next(Path(root).glob("dexbench/door/*/data/main_data.hdf5"))
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a rewritten file is read again
    fresh = training_episodes("door_open30", root=root)
    assert fresh.observations[0] is not a.observations[0]
    assert np.array_equal(fresh.observations[0], a.observations[0])


@needs_dapg
def test_rebuilt_dataset_keeps_its_identity(root, tmp_path):
    """A set rebuilt from the same seed (other day, worker count, chunking) has the same hash, so models and stored
    cells keyed by it stay valid on a new machine; the HDF5 file's bytes differ (its timestamps), the content not."""
    from bench.data import dataset_identity
    from data_collection import adroit

    adroit.build_dapg("door", episodes=8, seed=0, root=tmp_path, dapg_dir=DAPG_DIR, workers=2, chunk_size=3,
                      progress=False)
    a = Path(root) / "dexbench/door/dapg-expert-v0/data/main_data.hdf5"
    b = tmp_path / "dexbench/door/dapg-expert-v0/data/main_data.hdf5"
    assert a.read_bytes() != b.read_bytes()
    assert dataset_identity("door_open90", root=tmp_path) == dataset_identity("door_open90", root=root)
    other = tmp_path / "seed1"
    adroit.build_dapg("door", episodes=8, seed=1, root=other, dapg_dir=DAPG_DIR, workers=1, chunk_size=8,
                      progress=False)
    assert dataset_identity("door_open90", root=other)[1] != dataset_identity("door_open90", root=root)[1]


@needs_dapg
def test_dataset_summary_matches_the_episodes_and_is_read_from_its_cache(root, tmp_path, monkeypatch):
    import json

    import bench.data as data_mod
    from bench.data import DatasetSummary, dataset_summary

    full = training_episodes("door_open30", root=root)
    s = dataset_summary("door_open30", root=root, cache_dir=tmp_path)
    assert isinstance(s, DatasetSummary) and len(s) == len(full) == 8
    assert (s.dataset_id, s.dataset_hash) == (full.dataset_id, full.dataset_hash)
    assert np.array_equal(state_scale(s), state_scale(full)), "ghost L2 must not change by a single bit"
    (cached,) = tmp_path.glob("*.json")
    assert cached.name == f"{full.dataset_hash}.json"

    def no_read(*a, **k):
        raise AssertionError("the episodes were read although the summary is cached")

    monkeypatch.setattr(data_mod, "training_episodes", no_read)
    again = dataset_summary("door_close", root=root, cache_dir=tmp_path)  # same data, same selection
    assert np.array_equal(again.state_scale, s.state_scale) and len(again) == 8
    monkeypatch.undo()
    for bad in ("{not json", json.dumps({"format": 1}), json.dumps({**json.loads(cached.read_text()),
                                                                    "state_scale": [1.0, 2.0]}),
                json.dumps({**json.loads(cached.read_text()), "state_scale": [float("nan")] * 39})):
        cached.write_text(bad)
        fixed = dataset_summary("door_open30", root=root, cache_dir=tmp_path)
        assert np.array_equal(fixed.state_scale, state_scale(full)), f"a bad cache file was trusted: {bad[:40]}"
        assert json.loads(cached.read_text())["n_episodes"] == 8, "the bad cache file was not replaced"
    with pytest.raises(ValueError, match="floor"):
        state_scale(s, floor=0.5)


@needs_dapg
def test_a_generated_set_keeps_its_identity_under_other_cpu_kernels(tmp_path):
    """The same recipe built with other BLAS kernels (what another CPU picks) holds other bits, so a content hash
    would tie models and stored cells to one machine; the recipe identity does not change. A downloaded-style set
    (no generator in its provenance) is still identified by its content, which is cached beside it."""
    import json
    import subprocess
    import sys

    from bench.data import dataset_digest

    def build(root, env):
        code = ("from data_collection import adroit; adroit.build_dapg('door', episodes=3, seed=0, root=%r, "
                "dapg_dir=%r, workers=1, chunk_size=3, progress=False)" % (str(root), str(DAPG_DIR)))
        subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, env={**os.environ, **env})
        return root / "dexbench/door/dapg-expert-v0/data"

    a = build(tmp_path / "a", {})
    b = build(tmp_path / "b", {"OPENBLAS_CORETYPE": "Haswell"})
    if dataset_digest(a, content=True) == dataset_digest(b, content=True):
        pytest.skip("this CPU's default BLAS kernels give the same bits as Haswell's: nothing to compare")
    assert dataset_digest(a) == dataset_digest(b)
    meta = json.loads((b / "metadata.json").read_text())
    meta["dexbench_provenance"]["seed"] = 1  # another recipe is another dataset
    (b / "metadata.json").write_text(json.dumps(meta))
    assert dataset_digest(a) != dataset_digest(b)
    del meta["dexbench_provenance"]["generator"]  # not generated here: identified by its content
    (b / "metadata.json").write_text(json.dumps(meta))
    assert dataset_digest(b) == dataset_digest(b, content=True) and (b / DIGEST_CACHE).is_file()


@needs_dapg
def test_a_local_data_source_names_one_set_of_the_env(root):
    from bench.data import is_data_source

    b = training_episodes("door_open90", root=root, source="local:dexbench/door/dapg-expert-v0")
    assert b.dataset_id == "dexbench/door/dapg-expert-v0"
    assert b.dataset_hash == training_episodes("door_open90", root=root, source="dapg").dataset_hash
    with pytest.raises(DataError, match="dexbench/door/no-such-v0.*is not in"):
        training_episodes("door_open90", root=root, source="local:dexbench/door/no-such-v0")
    assert is_data_source("local:x/y-v0") and not is_data_source("local:") and not is_data_source("d4rl")
    import bench.data
    import bench.run

    assert bench.run.DATA_SOURCES == bench.data.DATA_SOURCES
