"""Training episodes of a task, as an `EpisodeBatch` (what `Planner.fit` takes).

`training_episodes(task, source="auto", root=None, max_episodes=None)`:

1. loads the task's training dataset (a family with an Adroit spec, `EnvFamily.adroit`:
   `data_collection.adroit.load_adroit_dataset(task.train_data, source, root)`, i.e. the local D4RL expert set,
   else the DAPG-regenerated one; any other family, e.g. block: the local set `task.dataset_id`);
2. keeps the episodes `task.episode_filter(ep)` accepts (the train side of half-side splits), at most
   `max_episodes` of them (first ones, in dataset order);
3. per episode: observations `(T+1, S)` (block: the flat `observation` entry), actions `(T, A)`, both float32,
   and the goal vector of the goal the episode *pursued*: `data_task.goal_vector(data_task.goal_from_episode(ep))`
   where `data_task` is the task the data was recorded for. Door and hammer data carry no per-episode goal and
   their tasks' `from_episode` answer with the *task's* goal (door_open30 would label the open-90 demos "30 deg");
   a planner conditioned on that would be trained on the test goal. So door data is labelled by `door_open90`
   (1.5708 rad) and hammer data by `hammer_full` (depth 0.0816) for every door / hammer task (`EnvFamily.data_task`); pen,
   relocate and block episodes carry their own goal.

Identity (goes into the checkpoint key): `dataset_id` is the loaded dataset's id, plus `#<split name>` when a split
filter applies and `[:N]` when `max_episodes` cuts it; `dataset_hash` (`dataset_digest`) is a sha256 of the
selection and the dataset's `metadata.json` less the fields that say when, where and how fast it was built. A set
this harness generated is identified by that recipe alone (generator, source, seed, episode count, policy file,
versions), because the same recipe gives other bits on another CPU (the BLAS kernels differ, the rollouts diverge):
its models and stored cells stay valid on every machine that rebuilds it. Any other set (a downloaded Minari set)
adds the content of its `main_data.hdf5` (every array and attribute, not the file's bytes, which carry HDF5
timestamps); that digest is computed once and cached in `<dataset>/data/.dexbench_digest.json` keyed by the file's
size and mtime (recomputed when either changes; when the folder is read-only it is simply recomputed each time).

Within a process the last `CACHE_SIZE` loads are kept (keyed by the dataset file's path, size and mtime and by
everything of the task that selects or labels episodes), so a sweep that runs many door cells in one worker reads
the 5000-episode set once (~15 s) instead of once per cell. Callers share the arrays and must not modify them.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from methods.base import EpisodeBatch

DIGEST_CACHE = ".dexbench_digest.json"
CACHE_SIZE = 2  # EpisodeBatches kept per process (0 disables)
_CACHE: OrderedDict = OrderedDict()


def data_task(task):
    """The task whose goals label the training episodes of `task`: its family's `data_task`, else itself (see the
    module docstring)."""
    from bench.tasks import get_task

    name = task.family.data_task
    return get_task(name) if name is not None else task


class DataError(RuntimeError):
    """A user-facing dataset problem: missing, empty after filtering, or of the wrong shape."""


# ---------------------------------------------------------------------------------------------------------------
# Metadata that records how and where a set was built, not what it holds: left out of the identity, so the same
# episodes regenerated on another day, machine or worker count give the same dataset hash (and model keys).
VOLATILE_METADATA = ("dataset_size",)
VOLATILE_PROVENANCE = ("created_utc", "command_line", "machine", "collection_seconds", "chunks_reused",
                       "chunks_generated", "workers", "chunk_size", "wall_s", "git")
DIGEST_VERSION = "content-v1"
# A set this harness generated (its metadata's provenance names a `generator`) is identified by its recipe, not by its
# content: the same recipe run on another CPU gives other bits (OpenBLAS picks its kernels by CPU, so the expert's
# actions differ in the last bits and the rollouts diverge), and a content hash would tie every model key and stored
# cell to the machine that built the data. These fields are what the episodes came out as, not how they were made.
RECIPE_VERSION = "recipe-v1"
CONTENT_METADATA = ("total_steps",)
CONTENT_PROVENANCE = ("stats_d4rl_reward", "unstable_episodes", "per_demo_replay", "tries", "n_successful_tries",
                      "success_rate", "rule_vs_info_flag_mismatches")


def _hdf5_content_digest(path: Path) -> str:
    """sha256 over every group's attributes and every dataset's name, dtype, shape and bytes, in sorted order: the
    file's content, independent of HDF5's object timestamps and layout (which differ between identical rebuilds)."""
    import h5py

    h = hashlib.sha256()

    def visit(group, prefix=""):
        for k in sorted(group.attrs):
            h.update(f"{prefix}@{k}={np.asarray(group.attrs[k]).tolist()!r};".encode())
        for name in sorted(group):
            obj = group[name]
            if isinstance(obj, h5py.Group):
                visit(obj, f"{prefix}/{name}")
            else:
                arr = np.ascontiguousarray(obj[()])
                h.update(f"{prefix}/{name}:{arr.dtype.str}:{arr.shape};".encode())
                h.update(arr.tobytes())

    with h5py.File(path, "r") as f:
        visit(f)
    return h.hexdigest()


def _file_digest(path: Path) -> str:
    """The content digest of `path`, cached beside it keyed by size and mtime."""
    st = path.stat()
    cache = path.parent / DIGEST_CACHE
    key = {"file": path.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns, "version": DIGEST_VERSION}
    try:
        cached = json.loads(cache.read_text())
        if {k: cached.get(k) for k in key} == key and isinstance(cached.get("sha256"), str):
            return cached["sha256"]
    except (OSError, ValueError):
        pass
    digest = _hdf5_content_digest(path)
    try:
        tmp = cache.with_name(cache.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps({**key, "sha256": digest}))
        os.replace(tmp, cache)
    except OSError:
        pass
    return digest


def _read_metadata(meta_path: Path):
    try:
        return json.loads(meta_path.read_text())
    except ValueError:
        return None  # not JSON: Minari will refuse it anyway


def is_generated(meta) -> bool:
    """Whether the metadata is of a set this harness generated (identified by its recipe)."""
    prov = meta.get("dexbench_provenance") if isinstance(meta, dict) else None
    return isinstance(prov, dict) and bool(prov.get("generator"))


def _stable_metadata(meta, recipe: bool = False) -> bytes:
    if isinstance(meta, dict):
        drop, drop_prov = VOLATILE_METADATA, VOLATILE_PROVENANCE
        if recipe:
            drop, drop_prov = drop + CONTENT_METADATA, drop_prov + CONTENT_PROVENANCE
        meta = {k: v for k, v in meta.items() if k not in drop}
        prov = meta.get("dexbench_provenance")
        if isinstance(prov, dict):
            meta["dexbench_provenance"] = {k: v for k, v in prov.items() if k not in drop_prov}
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), default=str).encode()


def dataset_digest(data_dir: str | os.PathLike, selection: str = "", content: bool = False) -> str:
    """The dataset's identity (16 hex digits), over `selection` and metadata.json less how and where it was built
    (`VOLATILE_*`). A set this harness generated is identified by its recipe (the metadata less `CONTENT_*` too), so
    the same generator, seed, episode count and versions give the same digest on any machine; any other set (a
    downloaded Minari dataset) by the content of its main_data.hdf5 as well. `content=True` adds the content for a
    generated set too: which bits this machine produced (for provenance, never for keys)."""
    data_dir = Path(data_dir)
    main = data_dir / "main_data.hdf5"
    h = hashlib.sha256()
    meta_path = data_dir / "metadata.json"
    meta = _read_metadata(meta_path) if meta_path.is_file() else None
    recipe = is_generated(meta) and not content
    if meta is not None:
        h.update(_stable_metadata(meta, recipe))
    elif meta_path.is_file():
        h.update(meta_path.read_bytes())
    if recipe:
        h.update(RECIPE_VERSION.encode())
    elif main.is_file():
        h.update(f"{DIGEST_VERSION}:{_file_digest(main)}".encode())
    h.update(selection.encode())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------------------
def _unreadable(task, root, err: Exception) -> DataError:
    from data_collection import minari_io

    base = minari_io.resolve_root(root)
    files = sorted(str(p) for p in Path(base).glob(f"*/{task.train_data}*/*/data/main_data.hdf5"))
    where = ", ".join(files) if files else str(base)
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return DataError(f"{task.id}: the dataset file is unreadable ({first}): {where}; it is truncated or corrupt, "
                     "regenerate it (the build command with --force) or delete it")


def _load_dataset(task, source: str, root, dataset_id: str | None = None):
    try:
        if dataset_id is not None:
            from data_collection import minari_io

            if not minari_io.local_exists(dataset_id, root):
                raise DataError(f"{task.id}: dataset {dataset_id} is not in {minari_io.resolve_root(root)}")
            return minari_io.load_local(dataset_id, root)
        return _open_dataset(task, source, root)
    except OSError as e:  # h5py: truncated file, bad signature, ...
        raise _unreadable(task, root, e) from None


DATA_SOURCES = ("auto", "dapg", "minari")  # bench.run keeps a copy, to stay torch-free at import (tested)
LOCAL_SOURCE = "local:"  # data source "local:<dataset id>": that local set of the task's env (a named data arm)


def is_data_source(source: str) -> bool:
    """Whether `source` names a data source: one of DATA_SOURCES, or local:<dataset id>."""
    return source in DATA_SOURCES or (source.startswith(LOCAL_SOURCE) and len(source) > len(LOCAL_SOURCE))


def _open_dataset(task, source: str, root):
    from data_collection import minari_io

    if source.startswith(LOCAL_SOURCE):
        dataset_id = source[len(LOCAL_SOURCE):]
        if not minari_io.local_exists(dataset_id, root):
            raise DataError(f"{task.id}: dataset {dataset_id} (data source {source}) is not in "
                            f"{minari_io.resolve_root(root)}")
        return minari_io.load_local(dataset_id, root)
    if task.family.adroit is None:  # a set built locally (the block expert set)
        if source not in ("auto", "local", "dapg"):
            raise DataError(f"{task.id}: data source {source!r} does not exist for {task.train_data}; use auto")
        if not minari_io.local_exists(task.dataset_id, root):
            raise DataError(f"{task.id}: dataset {task.dataset_id} is not in {minari_io.resolve_root(root)}; "
                            f"{task.family.data_hint}")
        return minari_io.load_local(task.dataset_id, root)
    from data_collection.adroit import load_adroit_dataset
    from data_collection.minari_io import DatasetError

    try:
        return load_adroit_dataset(task.train_data, source=source, root=root)
    except DatasetError as e:
        msg = str(e)
        if root is not None and "--out" not in msg and "build it with" in msg:
            msg = msg.rstrip("`") + f" --out {minari_io.resolve_root(root)}`"
        raise DataError(f"{task.id}: {msg}") from None


def _expected_action_dim(task) -> int:
    from bench.problem import planning_problem

    return planning_problem(task).action_dim


def training_episodes(task, source: str = "auto", root=None, max_episodes: int | None = None,
                      dataset_id: str | None = None) -> EpisodeBatch:
    """The task's training episodes (filtered, physical units, float32); see the module docstring. `dataset_id`
    reads another local dataset of the same env instead (e.g. a held-out set for `bench.diagnostics.gates`)."""
    if isinstance(task, str):
        from bench.tasks import get_task

        task = get_task(task)
    if max_episodes is not None and max_episodes <= 0:
        raise DataError(f"max_episodes must be positive (got {max_episodes})")
    ds = _load_dataset(task, source, root, dataset_id)
    dataset_id = ds.spec.dataset_id
    obs_dim = task.layout.obs_dim
    act_dim = _expected_action_dim(task)
    key = task.layout.obs_key
    labeller = data_task(task)
    cache_key = _cache_key(ds, task, labeller, act_dim, max_episodes)
    hit = _CACHE.get(cache_key) if cache_key is not None else None
    if hit is not None:
        _CACHE.move_to_end(cache_key)
        return EpisodeBatch(observations=list(hit.observations), actions=list(hit.actions), goals=list(hit.goals),
                            dataset_id=hit.dataset_id, dataset_hash=hit.dataset_hash)

    observations, actions, goals = [], [], []
    n_total = ds.total_episodes
    for i in range(n_total):
        try:
            ep = ds[i]
        except OSError as e:
            raise _unreadable(task, root, e) from None
        if not task.episode_filter(ep):
            continue
        obs = ep.observations
        if isinstance(obs, dict):
            if key is None or key not in obs:
                raise DataError(f"{task.id}: dataset {dataset_id} has dict observations "
                                f"({', '.join(obs)}), the task expects a flat vector")
            obs = obs[key]
        elif key is not None:
            raise DataError(f"{task.id}: dataset {dataset_id} has flat observations, the task expects a dict "
                            f"with {key!r}")
        obs = np.asarray(obs, dtype=np.float32)
        act = np.asarray(ep.actions, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != obs_dim:
            raise DataError(f"{task.id}: dataset {dataset_id} episode {i} has observations of shape "
                            f"{tuple(obs.shape)}, expected (T+1, {obs_dim}) for {task.env_id}")
        if act.ndim != 2 or act.shape[1] != act_dim:
            raise DataError(f"{task.id}: dataset {dataset_id} episode {i} has actions of shape "
                            f"{tuple(act.shape)}, expected (T, {act_dim}) for {task.env_id}")
        observations.append(obs)
        actions.append(act)
        goals.append(np.asarray(labeller.goal_vector(labeller.goal_from_episode(ep)), dtype=np.float32))
        if max_episodes is not None and len(observations) >= max_episodes:
            break
    if not observations:
        why = (f" after the {task.split.name} filter (train side: {task.split.train_side})"
               if task.split is not None else "")
        raise DataError(f"{task.id}: no training episodes in {dataset_id} ({n_total} episodes){why}")

    selection = _selection(task, max_episodes)
    data_dir = Path(ds.storage.data_path)
    batch = EpisodeBatch(
        observations=observations,
        actions=actions,
        goals=goals,
        dataset_id=dataset_id + selection,
        dataset_hash=dataset_digest(data_dir, selection),
    )
    size = CACHE_SIZE
    if cache_key is not None and size > 0:
        _CACHE[cache_key] = EpisodeBatch(observations=list(observations), actions=list(actions), goals=list(goals),
                                         dataset_id=batch.dataset_id, dataset_hash=batch.dataset_hash)
        while len(_CACHE) > size:
            _CACHE.popitem(last=False)
    return batch


def _cache_key(ds, task, labeller, act_dim: int, max_episodes) -> tuple | None:
    """What decides the loaded episodes: the file (path, size, mtime), the filter (the task's split and goal space,
    only when it has a split), the labelling task, the layout and the cut."""
    try:
        f = Path(ds.storage.data_path) / "main_data.hdf5"
        st = f.stat()
    except (AttributeError, OSError):
        return None
    split = None if task.split is None else (repr(task.split), repr(task.goal_space))
    return (str(f.resolve()), st.st_size, st.st_mtime_ns, split, labeller.id, task.layout.obs_key,
            task.layout.obs_dim, act_dim, max_episodes)


def _selection(task, max_episodes: int | None) -> str:
    selection = ""
    if task.split is not None:
        selection += f"#{task.split.name}"
    if max_episodes is not None:
        selection += f"[:{max_episodes}]"
    return selection


def candidate_dataset_ids(task, source: str = "auto") -> tuple[str, ...]:
    """The dataset ids (with the task's selection) that `dataset_identity(task, source)` can report, without the
    data: what a results store's cells are matched against when the dataset is not on this machine."""
    sel = _selection(task, None)
    if task.family.adroit is None:
        return (task.dataset_id + sel,)
    from data_collection.adroit import HUMAN_DATASET_ID, d4rl_dataset_id, dapg_dataset_id

    ids = {"auto": (d4rl_dataset_id(task.train_data), dapg_dataset_id(task.train_data)),
           "minari": (d4rl_dataset_id(task.train_data),), "dapg": (dapg_dataset_id(task.train_data),),
           "human": (HUMAN_DATASET_ID,)}.get(source, ())
    return tuple(i + sel for i in ids)


def dataset_identity(task, source: str = "auto", root=None, max_episodes: int | None = None) -> tuple[str, str]:
    """(dataset_id, dataset_hash) exactly as `training_episodes` would report them, without reading episodes."""
    if isinstance(task, str):
        from bench.tasks import get_task

        task = get_task(task)
    ds = _load_dataset(task, source, root)
    selection = _selection(task, max_episodes)
    try:
        return ds.spec.dataset_id + selection, dataset_digest(Path(ds.storage.data_path), selection)
    except OSError as e:
        raise _unreadable(task, root, e) from None


def state_scale(data, floor: float = 1e-3) -> np.ndarray:
    """Per-dimension std of the training observations, floored (constant dims get 1): the ghost-L2 normaliser.
    `data` is an `EpisodeBatch` or a `DatasetSummary` (which carries the same array, computed once)."""
    if isinstance(data, DatasetSummary):
        if data.floor != floor:
            raise ValueError(f"the summary's state scale has floor {data.floor}, not {floor}")
        return data.state_scale.copy()
    rows = np.concatenate(data.observations, axis=0).astype(np.float64)
    std = rows.std(axis=0)
    return np.where(std < floor, 1.0, std)


@dataclass(frozen=True)
class DatasetSummary:
    """What evaluating an already trained model needs of its training set, without the episodes: the identity
    that keys the model, the episode count and the ghost-L2 state scale. `dataset_summary` caches it on disk, so
    an evaluation-only run (a sweep worker, `bench.run` on a trained model) does not read the whole dataset."""

    dataset_id: str
    dataset_hash: str
    n_episodes: int
    state_scale: np.ndarray
    floor: float = 1e-3

    def __len__(self) -> int:
        return self.n_episodes


SUMMARY_FORMAT = 1


def summarize(data: EpisodeBatch, floor: float = 1e-3) -> DatasetSummary:
    return DatasetSummary(data.dataset_id, data.dataset_hash, len(data), state_scale(data, floor), floor)


def _summary_path(dataset_hash: str, cache_dir=None) -> Path:
    from methods.provenance import dexbench_home

    return (Path(cache_dir) if cache_dir else dexbench_home() / "data_summaries") / f"{dataset_hash}.json"


def dataset_summary(task, source: str = "auto", root=None, max_episodes: int | None = None, *,
                    cache_dir=None) -> DatasetSummary:
    """`summarize(training_episodes(...))`, from a cache file keyed by the dataset hash (content + selection)
    when one exists; else the episodes are read once and the cache written (best effort: a read-only home only
    costs the read each time). A cache file that does not parse or does not match is recomputed and replaced."""
    if isinstance(task, str):
        from bench.tasks import get_task

        task = get_task(task)
    dataset_id, dataset_hash = dataset_identity(task, source, root, max_episodes)
    path = _summary_path(dataset_hash, cache_dir)
    try:
        d = json.loads(path.read_text())
        if (d["format"], d["dataset_id"], d["dataset_hash"], d["obs_key"]) == (
                SUMMARY_FORMAT, dataset_id, dataset_hash, task.layout.obs_key):
            scale = np.asarray(d["state_scale"], dtype=np.float64)
            if scale.shape == (task.layout.obs_dim,) and np.isfinite(scale).all() and (scale > 0).all():
                return DatasetSummary(dataset_id, dataset_hash, int(d["n_episodes"]), scale, float(d["floor"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    summary = summarize(training_episodes(task, source, root, max_episodes))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"format": SUMMARY_FORMAT, "dataset_id": summary.dataset_id,
                                   "dataset_hash": summary.dataset_hash, "obs_key": task.layout.obs_key,
                                   "n_episodes": summary.n_episodes, "floor": summary.floor,
                                   "state_scale": summary.state_scale.tolist()}))
        os.replace(tmp, path)
    except OSError:
        pass
    return summary


__all__ = ["DataError", "DatasetSummary", "data_task", "dataset_digest", "dataset_identity",
           "dataset_summary", "state_scale", "summarize", "training_episodes"]
