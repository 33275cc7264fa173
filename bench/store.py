"""The results store: one JSON file per finished cell (one try of one method on one task), keyed by config hash.

    <root>/cells/<key[:2]>/<key>.json

A cell's key is a sha256 over everything that decides its numbers (`cell_key`): method, task, try, the preset
(training config, planner overrides, protocol), the trained model's key (method config + dataset id and hash), the
method's sampling-time settings (`bench.cells.sampling_settings`: a changed default guidance scale is a new cell),
the evaluation config, the guide file's sha256 and the device. A file is written under a temporary name in the same
folder, fsynced, then renamed, so a reader sees either nothing or a complete record: a sweep killed at any moment
leaves only finished cells, a rerun redoes the rest, and a cell can never be stored twice (one key, one file).
A file that does not parse, or whose stored key differs from its name, is reported as corrupt and ignored (the cell
is rerun and the file replaced).
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

FORMAT_VERSION = 2  # 2: the key includes the planner's sampling-time settings


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def cell_key(spec: dict) -> str:
    return hashlib.sha256(_canonical({"format_version": FORMAT_VERSION, **spec}).encode()).hexdigest()[:24]


class Store:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).expanduser()
        self.cells = self.root / "cells"
        self._seen: dict[str, int] = {}  # key -> mtime_ns of a file already validated (progress polls are cheap)

    def path(self, key: str) -> Path:
        return self.cells / key[:2] / f"{key}.json"

    def has(self, key: str) -> bool:
        try:
            mtime = self.path(key).stat().st_mtime_ns
        except OSError:
            return False
        if self._seen.get(key) == mtime:
            return True
        if self.get(key) is None:
            return False
        self._seen[key] = mtime
        return True

    def get(self, key: str) -> dict | None:
        p = self.path(key)
        try:
            rec = json.loads(p.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return None  # corrupt or half-readable: treated as not done (see `corrupt`)
        return rec if isinstance(rec, dict) and rec.get("key") == key else None

    def put(self, key: str, record: dict) -> Path:
        record = {**record, "key": key}
        p = self.path(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps(record, allow_nan=False, default=_jsonable))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
        return p

    def keys(self) -> list[str]:
        if not self.cells.is_dir():
            return []
        return sorted(p.stem for p in self.cells.glob("*/*.json"))

    def dataset_identities(self) -> dict[str, set[str]]:
        """Dataset id -> the dataset hashes the stored cells' models were trained on."""
        out: dict[str, set[str]] = {}
        for k in self.keys():
            ds = (self.get(k) or {}).get("dataset") or {}
            if ds.get("id") and ds.get("hash"):
                out.setdefault(ds["id"], set()).add(ds["hash"])
        return out

    def corrupt(self) -> list[Path]:
        """Files in the store that do not hold a valid record under their own key."""
        return [self.path(k) for k in self.keys() if self.get(k) is None]

    def unreadable(self, keys) -> list[Path]:
        """Of `keys`, the cells whose file exists but does not hold a valid record (read as not done)."""
        return [self.path(k) for k in keys if self.path(k).exists() and self.get(k) is None]

    def clean_temporaries(self) -> int:
        """Remove temp files left by writers that were killed mid-write (never read as results)."""
        n = 0
        for p in self.cells.glob("*/.*.tmp") if self.cells.is_dir() else []:
            p.unlink(missing_ok=True)
            n += 1
        return n


def _jsonable(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


__all__ = ["FORMAT_VERSION", "Store", "cell_key"]
