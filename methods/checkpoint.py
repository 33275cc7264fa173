"""One checkpoint format for every planner.

A checkpoint is a folder::

    model.safetensors    every tensor, keyed "<group>.<name>": model.*, ema.*, normalizer.*, dynamics.* ...
    config.json          format version, content key, method id + config, dataset id + hash, preset, training step,
                         tensor groups, sha256 + size of every other file, library versions (+ any extra fields,
                         e.g. the training-loop config)
    optimizer.pt         optimiser state_dict (optional; for resuming)
    training_state.pt    step, RNG states, ... (optional; for resuming)

``.pt`` files hold only tensors and plain containers and are read with ``torch.load(weights_only=True)``.

Writes are atomic: the folder is written under a temporary name next to the target and moved into place with
``os.replace``; an existing checkpoint of the same name is moved aside first and removed after the swap, so a reader
sees either the old or the new complete folder (a crash in the middle leaves a ``.<name>.tmp-*`` folder, never a
half-written checkpoint under the real name).

Loading verifies every file's sha256 against ``config.json`` (a truncated or altered file raises ``CheckpointError``
naming the file) and, given the expected ``CheckpointMeta``, checks method id, method config, dataset id, dataset hash
and preset, raising ``CheckpointConfigMismatch`` naming each mismatching field (e.g. ``method_config.horizon``).

``checkpoint_key(method_id, method_config, dataset_id, dataset_hash, preset)`` is a 16-hex-digit sha256 of the
canonical JSON of those five things (and the format version): the same method, config, data and preset give the same
key, so a run can look for ``<cache>/<key>/`` and reuse it.

Run folders: ``save_run_checkpoint(run_dir, step, ...)`` writes ``run_dir/checkpoints/step_XXXXXXXX/``, then points
``run_dir/checkpoints/LATEST`` (a one-line file, replaced atomically) at it and prunes older ones;
``latest_checkpoint(run_dir)`` follows the pointer. A folder holding a ``KEEP`` file (``keep_checkpoint``: the
step a finished training run ended at) is never pruned, so training a model further leaves the checkpoint that
earlier results were evaluated with; ``checkpoint_at(run_dir, step)`` finds it.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import os
import shutil
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from methods.provenance import file_sha256, package_versions

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "CheckpointConfigMismatch",
    "CheckpointMeta",
    "LoadedCheckpoint",
    "checkpoint_key",
    "to_jsonable",
    "save_checkpoint",
    "load_checkpoint",
    "save_run_checkpoint",
    "latest_checkpoint",
    "checkpoint_at",
    "checkpoint_step",
    "keep_checkpoint",
    "library_versions",
]

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
OPTIMIZER_FILE = "optimizer.pt"
KEEP_FILE = "KEEP"
TRAINING_STATE_FILE = "training_state.pt"
LATEST_FILE = "LATEST"
CHECKPOINTS_DIR = "checkpoints"
VALIDATED_FIELDS = ("method_id", "method_config", "dataset_id", "dataset_hash", "preset")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, truncated, or from another run."""


class CheckpointConfigMismatch(CheckpointError):
    def __init__(self, path: Path, mismatches: list[tuple[str, Any, Any]]):
        self.path = path
        self.mismatches = mismatches
        self.field = mismatches[0][0]
        lines = [f"  {f}: checkpoint has {_short(got)}, expected {_short(exp)}" for f, got, exp in mismatches]
        super().__init__(
            f"checkpoint {path} does not match the expected configuration "
            f"(mismatching field {self.field!r}):\n" + "\n".join(lines)
        )


def _short(v: Any, n: int = 120) -> str:
    s = json.dumps(v, sort_keys=True) if not isinstance(v, str) else repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


# ---------------------------------------------------------------------------------------------------------------
def to_jsonable(obj: Any) -> Any:
    """Canonical JSON-able form: dataclasses -> dicts, tuples -> lists, paths/dtypes/enums -> strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, (Path, torch.dtype, torch.device)):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:  # numpy / torch scalar
        return to_jsonable(obj.item())
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"cannot put a {type(obj).__name__} into a checkpoint config")


def _canonical(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclass
class CheckpointMeta:
    """What a checkpoint was trained as/on; validated when loading."""

    method_id: str
    method_config: Any  # a config dataclass or dict
    dataset_id: str
    dataset_hash: str
    preset: Any = None

    def as_dict(self) -> dict:
        return {f: to_jsonable(getattr(self, f)) for f in VALIDATED_FIELDS}

    def key(self) -> str:
        return checkpoint_key(self.method_id, self.method_config, self.dataset_id, self.dataset_hash, self.preset)


def checkpoint_key(
    method_id: str, method_config: Any, dataset_id: str, dataset_hash: str, preset: Any = None, length: int = 16
) -> str:
    payload = _canonical(
        {
            "format_version": FORMAT_VERSION,
            "method_id": method_id,
            "method_config": method_config,
            "dataset_id": dataset_id,
            "dataset_hash": dataset_hash,
            "preset": preset,
        }
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:length]


def library_versions() -> dict[str, str]:
    out = package_versions(("diffusers", "safetensors", "numpy", "dexbench"))
    return {"python": out.pop("python"), "torch": torch.__version__, **out}


def _state_of(obj: Any) -> Mapping[str, torch.Tensor]:
    if isinstance(obj, nn.Module) or (hasattr(obj, "state_dict") and not isinstance(obj, Mapping)):
        return obj.state_dict()
    return obj


def _flatten_groups(groups: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    flat: dict[str, torch.Tensor] = {}
    for prefix, obj in groups.items():
        if not prefix or "." in prefix:
            raise ValueError(f"tensor group names must be non-empty and dot-free, got {prefix!r}")
        for name, t in _state_of(obj).items():
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"{prefix}.{name} is a {type(t).__name__}, not a tensor")
            # clone: safetensors refuses tensors sharing storage (tied weights, views)
            flat[f"{prefix}.{name}"] = t.detach().to("cpu").contiguous().clone()
    return flat


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------------------
def save_checkpoint(
    folder: str | os.PathLike,
    groups: Mapping[str, Any],
    meta: CheckpointMeta,
    *,
    step: int = 0,
    optimizer_state: Mapping | None = None,
    training_state: Mapping | None = None,
    extra_config: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically and return its path.

    ``groups`` maps a prefix (``"model"``, ``"ema"``, ``"normalizer"``, ``"dynamics"`` ...) to a module, an object
    with ``state_dict()`` or a dict of tensors."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        flat = _flatten_groups(groups)
        save_file(flat, str(tmp / WEIGHTS_FILE), metadata={"format": "pt", "key": meta.key()})
        if optimizer_state is not None:
            torch.save(optimizer_state, tmp / OPTIMIZER_FILE)
        if training_state is not None:
            torch.save(training_state, tmp / TRAINING_STATE_FILE)
        files = {}
        for name in (WEIGHTS_FILE, OPTIMIZER_FILE, TRAINING_STATE_FILE):
            p = tmp / name
            if p.exists():
                files[name] = {"sha256": file_sha256(p), "bytes": p.stat().st_size}
        config = {
            "format_version": FORMAT_VERSION,
            "key": meta.key(),
            **meta.as_dict(),
            "step": int(step),
            "groups": sorted(groups),
            "files": files,
            "versions": library_versions(),
        }
        for k, v in (extra_config or {}).items():
            if k in config:
                raise ValueError(f"extra_config field {k!r} collides with a reserved checkpoint field")
            config[k] = to_jsonable(v)
        with open(tmp / CONFIG_FILE, "w") as f:
            json.dump(config, f, indent=2, sort_keys=True, allow_nan=False)
            f.write("\n")
        for p in tmp.iterdir():
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
        _fsync_dir(tmp)
        if folder.exists():
            old = folder.parent / f".{folder.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            os.replace(folder, old)
            os.replace(tmp, folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, folder)
        _fsync_dir(folder.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


@dataclass
class LoadedCheckpoint:
    path: Path
    config: dict
    tensors: dict[str, torch.Tensor]
    map_location: Any = "cpu"

    @property
    def step(self) -> int:
        return int(self.config["step"])

    @property
    def key(self) -> str:
        return self.config["key"]

    def group(self, prefix: str) -> dict[str, torch.Tensor]:
        p = prefix + "."
        out = {k[len(p):]: v for k, v in self.tensors.items() if k.startswith(p)}
        if not out and prefix not in self.config.get("groups", []):
            raise KeyError(
                f"checkpoint {self.path} has no tensor group {prefix!r}; groups: {self.config.get('groups')}"
            )
        return out

    def load_into(self, module: nn.Module, prefix: str = "model", strict: bool = True):
        return module.load_state_dict(self.group(prefix), strict=strict)

    def _load_pt(self, name: str):
        p = self.path / name
        if name not in self.config.get("files", {}):
            raise CheckpointError(f"checkpoint {self.path} has no {name}")
        try:
            return torch.load(p, map_location=self.map_location, weights_only=True)
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"cannot read checkpoint file {p}: {e}") from e

    def optimizer_state(self) -> dict:
        return self._load_pt(OPTIMIZER_FILE)

    def training_state(self) -> dict:
        return self._load_pt(TRAINING_STATE_FILE)


def _diff(got: Any, exp: Any, path: str, out: list) -> None:
    if isinstance(got, dict) and isinstance(exp, dict):
        for k in sorted(set(got) | set(exp)):
            sub = f"{path}.{k}"
            if k not in got:
                out.append((sub, "<missing>", exp[k]))
            elif k not in exp:
                out.append((sub, got[k], "<missing>"))
            else:
                _diff(got[k], exp[k], sub, out)
    elif isinstance(got, list) and isinstance(exp, list) and len(got) == len(exp):
        for i, (g, e) in enumerate(zip(got, exp)):
            _diff(g, e, f"{path}[{i}]", out)
    elif got != exp or isinstance(got, bool) != isinstance(exp, bool):
        out.append((path, got, exp))


def validate_config(path: Path, config: Mapping, expected: CheckpointMeta | Mapping) -> None:
    exp = expected.as_dict() if isinstance(expected, CheckpointMeta) else to_jsonable(expected)
    mismatches: list = []
    for f in VALIDATED_FIELDS:
        if f in exp:
            _diff(config.get(f, "<missing>"), exp[f], f, mismatches)
    if mismatches:
        raise CheckpointConfigMismatch(path, mismatches)


def load_checkpoint(
    folder: str | os.PathLike,
    expected: CheckpointMeta | Mapping | None = None,
    *,
    map_location: Any = "cpu",
    verify: bool = True,
) -> LoadedCheckpoint:
    """Read a checkpoint folder; ``expected`` (meta or dict of the validated fields) must match its config."""
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg_path = folder / CONFIG_FILE
    if not folder.is_dir():
        raise CheckpointError(f"no checkpoint folder at {folder}")
    try:
        with open(cfg_path) as f:
            config = json.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {folder} has no {CONFIG_FILE}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"corrupt checkpoint file {cfg_path}: {e}") from None
    if config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {folder} has format version {config.get('format_version')}, expected {FORMAT_VERSION}"
        )
    if expected is not None:
        validate_config(folder, config, expected)
    if verify:
        for name, info in config.get("files", {}).items():
            p = folder / name
            if not p.exists():
                raise CheckpointError(f"checkpoint file {p} is missing")
            size = p.stat().st_size
            if size != info["bytes"] or file_sha256(p) != info["sha256"]:
                raise CheckpointError(
                    f"corrupt checkpoint file {p}: {size} bytes, expected {info['bytes']}; sha256 does not match "
                    "config.json (truncated or modified)"
                )
    w = folder / WEIGHTS_FILE
    try:
        dev = map_location if isinstance(map_location, str) else str(torch.device(map_location))
        tensors = load_file(str(w), device=dev)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint file {w} is missing") from None
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error type
        raise CheckpointError(f"corrupt checkpoint file {w}: {e}") from e
    return LoadedCheckpoint(folder, config, tensors, map_location)


# ---------------------------------------------------------------------------------------------------------------
def save_run_checkpoint(run_dir: str | os.PathLike, step: int, groups: Mapping[str, Any], meta: CheckpointMeta,
                        *, keep: int = 2, **kwargs) -> Path:
    """Save ``run_dir/checkpoints/step_XXXXXXXX``, point ``LATEST`` at it, keep the newest ``keep``."""
    ckdir = Path(run_dir) / CHECKPOINTS_DIR
    folder = save_checkpoint(ckdir / f"step_{int(step):08d}", groups, meta, step=step, **kwargs)
    _atomic_write_text(ckdir / LATEST_FILE, folder.name + "\n")
    if keep > 0:
        done = sorted(p for p in ckdir.glob("step_*")
                      if p.is_dir() and p.name != folder.name and not (p / KEEP_FILE).exists())
        for p in done[: max(0, len(done) - (keep - 1))]:
            shutil.rmtree(p, ignore_errors=True)
    return folder


def keep_checkpoint(folder: str | os.PathLike,
                    why: str = "kept: the step a finished training run ended at") -> None:
    """Exempt one checkpoint folder from pruning (a finished run's last step, a learning curve's point)."""
    _atomic_write_text(Path(folder) / KEEP_FILE, why + "\n")


def checkpoint_step(folder: str | os.PathLike) -> int | None:
    """The training step a ``step_XXXXXXXX`` folder holds (None for any other name)."""
    digits = Path(folder).name.removeprefix("step_")
    return int(digits) if digits.isdigit() and Path(folder).name.startswith("step_") else None


def checkpoint_at(run_dir: str | os.PathLike, step: int) -> Path:
    """The checkpoint folder of exactly `step`; CheckpointError naming the steps there are if it is gone."""
    ckdir = Path(run_dir) / CHECKPOINTS_DIR
    p = ckdir / f"step_{int(step):08d}"
    if not p.is_dir():
        have = sorted(s for q in ckdir.glob("step_*") if q.is_dir() and (s := checkpoint_step(q)) is not None)
        raise CheckpointError(f"{ckdir} has no checkpoint of step {step} (it has: "
                              f"{', '.join(map(str, have)) or 'none'})")
    return p


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    ckdir = Path(run_dir) / CHECKPOINTS_DIR
    try:
        name = (ckdir / LATEST_FILE).read_text().strip()
    except FileNotFoundError:
        return None
    p = ckdir / name
    if not p.is_dir():
        raise CheckpointError(f"{ckdir / LATEST_FILE} points at {name}, which does not exist")
    return p
