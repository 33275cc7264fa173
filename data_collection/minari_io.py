"""Writing and finding the harness's Minari (hdf5) datasets.

A dataset is assembled in a staging root inside the work folder (`<root>/.partial/<dataset-id>/staging`) and
moved into place with one `os.replace` once complete, so an interrupted assembly never leaves a half-written
dataset where `minari.load_dataset` would find it.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np


class DatasetError(RuntimeError):
    """A user-facing problem with a dataset (exists already, missing, cannot be downloaded)."""


def default_root() -> Path:
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def resolve_root(root: str | os.PathLike | None) -> Path:
    return Path(root).expanduser().resolve() if root is not None else default_root()


@contextmanager
def minari_root(root: str | os.PathLike | None) -> Iterator[Path]:
    """Point minari (which reads MINARI_DATASETS_PATH at call time) at `root` for the duration; then restore."""
    path = resolve_root(root)
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield path
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def dataset_path(root: str | os.PathLike | None, dataset_id: str) -> Path:
    return resolve_root(root) / dataset_id


def partial_path(root: str | os.PathLike | None, dataset_id: str) -> Path:
    return resolve_root(root) / ".partial" / dataset_id


def dir_size_bytes(path: str | os.PathLike) -> int:
    """Disk usage like `du -sb` (apparent bytes of all files)."""
    try:
        out = subprocess.run(["du", "-sb", str(path)], capture_output=True, text=True, check=True).stdout
        return int(out.split()[0])
    except (OSError, subprocess.CalledProcessError, ValueError):
        return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def episode_buffer(episode: dict, index: int, seed: int | None, rewards: np.ndarray, success_key: str = "success"):
    """A minari EpisodeBuffer from one episode in the chunk layout (state/<key> entries become infos['state']).

    `episode["observations"]` is an array, or a dict of arrays for dict-observation envs (the block env);
    `episode[success_key]` becomes `infos[success_key]` (Adroit: "success", block: "is_success").
    """
    from minari.data_collector.episode_buffer import EpisodeBuffer

    T = len(episode["actions"])
    truncations = np.zeros(T, dtype=bool)
    truncations[-1] = True
    state = {k.split("/", 1)[1]: np.asarray(v) for k, v in episode.items() if k.startswith("state/")}
    obs = episode["observations"]
    obs = {k: np.asarray(v) for k, v in obs.items()} if isinstance(obs, dict) else np.asarray(obs)
    return EpisodeBuffer(
        id=index, seed=seed, observations=obs,
        actions=np.asarray(episode["actions"]), rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.zeros(T, dtype=bool), truncations=truncations,
        infos={success_key: np.asarray(episode[success_key], dtype=bool), "state": state},
    )


def write_dataset(dataset_id: str, root: str | os.PathLike | None, batches: Iterable[list], env_spec,
                  create_kwargs: dict, extra_metadata_fn, force: bool = False) -> Path:
    """Create `dataset_id` under `root` from batches of EpisodeBuffers (streamed, one hdf5 append per batch).

    `extra_metadata_fn()` is called after all batches are written and returns JSON-serialisable metadata to add.
    """
    import minari
    from minari.namespace import create_namespace, list_local_namespaces

    final = dataset_path(root, dataset_id)
    if final.exists() and not force:
        raise DatasetError(f"dataset {dataset_id} already exists at {final}; pass --force to overwrite it")
    staging_root = partial_path(root, dataset_id) / "staging"
    shutil.rmtree(staging_root, ignore_errors=True)
    dataset = None
    with minari_root(staging_root):
        for batch in batches:
            if not batch:
                continue
            if dataset is None:
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message="`author_email` is set to None")
                    dataset = minari.create_dataset_from_buffers(
                        dataset_id=dataset_id, buffer=batch, env=env_spec, eval_env=env_spec,
                        data_format="hdf5", **create_kwargs,
                    )
            else:
                dataset.storage.update_episodes(batch)
        if dataset is None:
            raise DatasetError("no episodes to write")
        dataset.storage.update_metadata(extra_metadata_fn())
    with minari_root(root):
        if final.exists():
            shutil.rmtree(final)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging_root / dataset_id, final)
        namespace = dataset_id.rsplit("/", 1)[0] if "/" in dataset_id else None
        if namespace and namespace not in list_local_namespaces():
            create_namespace(namespace)
    shutil.rmtree(staging_root, ignore_errors=True)
    return final


def load_local(dataset_id: str, root: str | os.PathLike | None = None):
    import minari

    with minari_root(root):
        return minari.load_dataset(dataset_id)


def local_exists(dataset_id: str, root: str | os.PathLike | None = None) -> bool:
    return (dataset_path(root, dataset_id) / "data" / "metadata.json").is_file()


def minari_offline_help(dataset_id: str, root: Path) -> str:
    return (
        f"Minari dataset {dataset_id} is not in {root} and could not be downloaded. On a machine with network run "
        f"`minari download {dataset_id}`, then copy the folder ~/.minari/datasets/{dataset_id} to "
        f"{root / dataset_id} (i.e. $MINARI_DATASETS_PATH/{dataset_id}); or regenerate an expert set offline with "
        f"`python -m data_collection.adroit --task {dataset_id.split('/')[1]} --source dapg`"
    )


MINARI_HUB = ("huggingface.co", 443)


def _hub_reachable(timeout: float = 5.0) -> bool:
    """Quick TCP probe of the Minari hub, so an offline machine fails at once instead of after HTTP retries."""
    if any(os.environ.get(v, "").strip().lower() in ("1", "true", "yes", "on")
           for v in ("DEXBENCH_OFFLINE", "HF_HUB_OFFLINE")):
        return False
    try:
        with socket.create_connection(MINARI_HUB, timeout=timeout):
            return True
    except OSError:
        return False


def load_or_download(dataset_id: str, root: str | os.PathLike | None = None):
    """A D4RL Minari dataset: local, else `minari.download_dataset`; any failure there becomes one clear error."""
    import minari

    with minari_root(root) as path:
        if local_exists(dataset_id, path):
            return minari.load_dataset(dataset_id)
        if not _hub_reachable():
            raise DatasetError(f"{minari_offline_help(dataset_id, path)} [no network]")
        try:
            minari.download_dataset(dataset_id)
        except Exception as exc:  # network errors come in many types (requests, huggingface_hub, google, OSError)
            raise DatasetError(f"{minari_offline_help(dataset_id, path)} [{type(exc).__name__}]") from None
        return minari.load_dataset(dataset_id)
