"""Safe loading of the DAPG expert policies and human demos of the public hand_dapg repository.

The policy pickles were written by mjrl (not installed, not needed) with a 2019 torch. They are read here with an
allow-list unpickler (`data_collection.safe_pickle`): every global the stream names is mapped to a harmless stand-in, and
any other global is refused with `UnsafePickleError` before anything is called. The torch tensors inside are
nested legacy torch-serialised blobs; those are read with `torch.load(..., weights_only=True)` (torch's own
restricted unpickler) and turned into numpy arrays. No code from the files is ever executed.

Locating files: `--dapg-dir DIR`, else `$HAND_DAPG_DIR`, laid out like hand_dapg's `dapg/` folder
(`policies/<task>-v0.pickle`, `demonstrations/<task>-v0_demos.pickle`); else a cache dir
(`$DEXBENCH_CACHE` or `~/.cache/dexbench/hand_dapg`) that can be filled by a download checked against the pinned
sha256 sums below.
"""
from __future__ import annotations

import hashlib
import os
import urllib.error
import urllib.request
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_collection.adroit_specs import ADROIT_TASKS, adroit_spec
from methods.provenance import file_sha256
from data_collection.safe_pickle import (  # noqa: F401  (re-exported: the loader's public names)
    _NUMPY_GLOBALS,
    _POLICY_GLOBALS,
    AllowListUnpickler,
    DapgLoadError,
    Nonlinearity,
    StandInFCNetwork,
    StandInLinear,
    StandInMLP,
    StandInModuleList,
    UnsafePickleError,
    restricted_load,
)

# sha256 of the public hand_dapg files (aravindr93/hand_dapg, master, dapg/...).
PINNED_SHA256 = {
    "policies/door-v0.pickle": "288dd2131b905e40852d9eb032595bb9b3aa90b0502e9341e6b0e128b803478f",
    "policies/hammer-v0.pickle": "14c6b603af09acf87247f8b45d58f9671790d8e4ca0c48c8db5e1f7c98126ef4",
    "policies/pen-v0.pickle": "061dba4907a76b83139ae5a8d0809faa9774dd028d12ce869036b620bd728740",
    "policies/relocate-v0.pickle": "41432c3125c97a8eb101d5d482f062b1f9bb72239a3abccae7428ef0e66413fc",
    "demonstrations/door-v0_demos.pickle": "d6ec9a090261f901e5c9bf10082799e30c8d34c3f28aef4026e492a1aefc96c3",
}
RAW_URL = "https://raw.githubusercontent.com/aravindr93/hand_dapg/master/dapg/{rel}"
REPO_URL = "https://github.com/aravindr93/hand_dapg"


# --------------------------------------------------------------------------------------------------------------
# The policy.


@dataclass
class DapgPolicy:
    """The DAPG Gaussian MLP policy as numpy float64 arrays."""

    task: str
    weights: list[np.ndarray]  # (out, in) each, like torch's Linear
    biases: list[np.ndarray]
    in_shift: np.ndarray
    in_scale: np.ndarray
    out_shift: np.ndarray
    out_scale: np.ndarray
    log_std: np.ndarray
    nonlinearity: str = "tanh"
    sha256: str = ""
    path: str = ""
    layer_sizes: tuple[int, ...] = field(init=False)

    def __post_init__(self):
        self.layer_sizes = (self.weights[0].shape[1],) + tuple(w.shape[0] for w in self.weights)
        self._act = np.tanh if self.nonlinearity == "tanh" else (lambda x: np.maximum(x, 0.0))
        self._std = np.exp(self.log_std)

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_act", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._act = np.tanh if self.nonlinearity == "tanh" else (lambda x: np.maximum(x, 0.0))

    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float64) - self.in_shift) / (self.in_scale + 1e-8)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = self._act(x @ w.T + b)
        out = x @ self.weights[-1].T + self.biases[-1]
        return out * self.out_scale + self.out_shift

    def sample_action(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean = self.mean_action(obs)
        return mean + self._std * rng.standard_normal(mean.shape)


def _as_f64(x, what: str, source: str) -> np.ndarray:
    if isinstance(x, np.ndarray):
        return x.astype(np.float64)
    raise DapgLoadError(f"{source}: {what} is {type(x).__name__}, expected an array")


def policy_from_object(obj, task: str, source: str) -> DapgPolicy:
    """Pull the MLP out of the unpickled stand-in objects and check its architecture against the task spec."""
    spec = adroit_spec(task)
    if not isinstance(obj, StandInMLP):
        raise DapgLoadError(f"{source}: top-level object is {type(obj).__name__}, expected an mjrl Gaussian MLP")
    model = getattr(obj, "model", None)
    if not isinstance(model, StandInFCNetwork):
        raise DapgLoadError(f"{source}: MLP has no FCNetwork `model`")
    modules = getattr(model, "_modules", {}) or {}
    fc_layers = modules.get("fc_layers", getattr(model, "fc_layers", None))
    if not isinstance(fc_layers, StandInModuleList):
        raise DapgLoadError(f"{source}: FCNetwork has no ModuleList `fc_layers`")
    layers = list(getattr(fc_layers, "_modules", {}).values())
    if not layers or not all(isinstance(layer, StandInLinear) for layer in layers):
        raise DapgLoadError(f"{source}: fc_layers must be a list of Linear layers")
    weights, biases = [], []
    for k, layer in enumerate(layers):
        params = getattr(layer, "_parameters", {})
        weights.append(_as_f64(params.get("weight"), f"layer {k} weight", source))
        biases.append(_as_f64(params.get("bias"), f"layer {k} bias", source))
    nonlin = getattr(model, "nonlinearity", Nonlinearity("tanh"))
    nonlin = nonlin.name if isinstance(nonlin, Nonlinearity) else "tanh"

    def transform(name):
        buffers = getattr(model, "_buffers", {}) or {}
        value = buffers.get(name, getattr(model, name, None))
        return _as_f64(value, name, source)

    log_std = getattr(obj, "log_std", None)
    if log_std is None:
        log_std = getattr(obj, "log_std_val", None)
    policy = DapgPolicy(
        task=task, weights=weights, biases=biases,
        in_shift=transform("in_shift"), in_scale=transform("in_scale"),
        out_shift=transform("out_shift"), out_scale=transform("out_scale"),
        log_std=_as_f64(log_std, "log_std", source).reshape(-1), nonlinearity=nonlin,
    )
    # Architecture check against the env.
    sizes = policy.layer_sizes
    if sizes[0] != spec.obs_dim or sizes[-1] != spec.action_dim:
        raise DapgLoadError(
            f"{source}: policy maps {sizes[0]} -> {sizes[-1]} (layers {'-'.join(map(str, sizes))}) but "
            f"{spec.env_id} has obs {spec.obs_dim}, action {spec.action_dim}: wrong file for task {task!r}?"
        )
    for k, (w, b) in enumerate(zip(weights, biases)):
        if w.ndim != 2 or b.shape != (w.shape[0],) or (k and w.shape[1] != weights[k - 1].shape[0]):
            raise DapgLoadError(f"{source}: inconsistent layer shapes at layer {k}: {w.shape}, {b.shape}")
    for name, n in (("in_shift", spec.obs_dim), ("in_scale", spec.obs_dim), ("out_shift", spec.action_dim),
                    ("out_scale", spec.action_dim), ("log_std", spec.action_dim)):
        if getattr(policy, name).shape != (n,):
            raise DapgLoadError(f"{source}: {name} has shape {getattr(policy, name).shape}, expected ({n},)")
    return policy


sha256_of = file_sha256


def _read_checked(path: Path, rel: str) -> tuple[bytes, str]:
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    pinned = PINNED_SHA256.get(rel)
    if pinned is not None and digest != pinned:
        warnings.warn(
            f"{path}: sha256 {digest} differs from the pinned hand_dapg file ({pinned}); "
            "loading it anyway through the allow-list unpickler (your own policy?)",
            stacklevel=3,
        )
    return data, digest


def load_policy_file(path: str | os.PathLike, task: str) -> DapgPolicy:
    """Load a DAPG policy pickle through the allow-list unpickler. A sha256 other than the pin only warns."""
    path = Path(path)
    data, digest = _read_checked(path, f"policies/{task}-v0.pickle")
    obj = restricted_load(data, _POLICY_GLOBALS, str(path))
    policy = policy_from_object(obj, task, str(path))
    policy.sha256 = digest
    policy.path = str(path)
    return policy


def load_demos_file(path: str | os.PathLike, task: str = "door") -> list[dict]:
    """Load a hand_dapg demos pickle (a list of dicts of numpy arrays) with a numpy-only allow-list."""
    path = Path(path)
    data, _ = _read_checked(path, f"demonstrations/{task}-v0_demos.pickle")
    demos = restricted_load(data, _NUMPY_GLOBALS, str(path))
    if not isinstance(demos, list) or not all(isinstance(d, dict) for d in demos):
        raise DapgLoadError(f"{path}: expected a list of demo dicts")
    for k, d in enumerate(demos):
        for key in ("observations", "actions"):
            if not isinstance(d.get(key), np.ndarray):
                raise DapgLoadError(f"{path}: demo {k} has no array {key!r}")
    return demos


# --------------------------------------------------------------------------------------------------------------
# Locating and fetching files.


def cache_dir() -> Path:
    return Path(os.environ.get("DEXBENCH_CACHE") or Path.home() / ".cache" / "dexbench" / "hand_dapg")


def _missing_help(rel: str) -> str:
    return (
        f"hand_dapg file {rel} not found. Get it from {REPO_URL} (folder dapg/{rel}) and pass "
        "--dapg-dir DIR (or set HAND_DAPG_DIR=DIR) where DIR holds policies/ and demonstrations/"
    )


def download(rel: str, dest_dir: Path | None = None, timeout: float = 30.0) -> Path:
    """Fetch `rel` from hand_dapg master into the cache, checked against the pinned sha256."""
    if rel not in PINNED_SHA256:
        raise DapgLoadError(f"no pinned sha256 for {rel}; refusing to download it")
    dest = (dest_dir or cache_dir()) / rel
    dest.parent.mkdir(parents=True, exist_ok=True)
    url = RAW_URL.format(rel=rel)
    tmp = dest.with_name(dest.name + f".part{os.getpid()}")
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp, open(tmp, "wb") as f:
            while block := resp.read(1 << 16):
                f.write(block)
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        tmp.unlink(missing_ok=True)
        raise DapgLoadError(f"download of {url} failed ({exc}). {_missing_help(rel)}") from None
    digest = sha256_of(tmp)
    if digest != PINNED_SHA256[rel]:
        tmp.unlink(missing_ok=True)
        raise DapgLoadError(f"downloaded {url} has sha256 {digest}, expected {PINNED_SHA256[rel]}; deleted it")
    os.replace(tmp, dest)
    return dest


def locate(rel: str, dapg_dir: str | os.PathLike | None = None, allow_download: bool = True) -> Path:
    """Find `rel` (e.g. 'policies/door-v0.pickle') in dapg_dir / $HAND_DAPG_DIR / the cache, else download it."""
    explicit = dapg_dir or os.environ.get("HAND_DAPG_DIR")
    for base in ([Path(explicit)] if explicit else []) + [cache_dir()]:
        candidate = base / rel
        if candidate.is_file():
            return candidate
    if not allow_download:
        raise DapgLoadError(_missing_help(rel))
    where = f"not in {explicit}; " if explicit else ""
    try:
        return download(rel)
    except DapgLoadError as exc:
        raise DapgLoadError(f"{where}{exc}") from None


def load_policy(task: str, dapg_dir: str | os.PathLike | None = None, allow_download: bool = True) -> DapgPolicy:
    if task not in ADROIT_TASKS:
        raise DapgLoadError(f"unknown Adroit task {task!r}; valid: {', '.join(ADROIT_TASKS)}")
    return load_policy_file(locate(f"policies/{task}-v0.pickle", dapg_dir, allow_download), task)


def load_demos(task: str = "door", dapg_dir: str | os.PathLike | None = None,
               allow_download: bool = True) -> tuple[list[dict], str]:
    path = locate(f"demonstrations/{task}-v0_demos.pickle", dapg_dir, allow_download)
    return load_demos_file(path, task), sha256_of(path)
