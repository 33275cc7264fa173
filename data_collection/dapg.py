"""Safe loading of the DAPG expert policies and human demos of the public hand_dapg repository.

The policy pickles were written by mjrl (not installed, not needed) with a 2019 torch. They are read here with an
allow-list unpickler: every global the stream names is mapped to a harmless stand-in defined in this module, and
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
import io
import os
import pickle
import urllib.error
import urllib.request
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_collection.adroit_specs import ADROIT_TASKS, adroit_spec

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


class DapgLoadError(RuntimeError):
    """A DAPG policy or demo file cannot be found, fetched or understood."""


class UnsafePickleError(DapgLoadError):
    """A pickle names a global outside the allow-list, or cannot be read by the restricted unpickler."""


# --------------------------------------------------------------------------------------------------------------
# Stand-ins for the globals the hand_dapg pickles name.


class _FrozenClass(type):
    """Stand-in classes cannot be modified by a pickle (BUILD on a class object would setattr on it)."""

    def __setattr__(cls, name, value):
        raise UnsafePickleError(f"a pickle tried to set {name!r} on the stand-in class {cls.__name__}")

    def __delattr__(cls, name):
        raise UnsafePickleError(f"a pickle tried to delete {name!r} from the stand-in class {cls.__name__}")


class _AttrHolder(metaclass=_FrozenClass):
    """Plain attribute holder: NEWOBJ creates it, BUILD fills its __dict__. Nothing is ever called on it."""

    _pickled_name = "?"

    def __repr__(self) -> str:
        return f"<{self._pickled_name} stand-in: {sorted(self.__dict__)}>"


class StandInMLP(_AttrHolder):
    _pickled_name = "mjrl.policies.gaussian_mlp.MLP"


class StandInFCNetwork(_AttrHolder):
    _pickled_name = "mjrl.utils.fc_network.FCNetwork"


class StandInLinear(_AttrHolder):
    _pickled_name = "torch.nn.modules.linear.Linear"


class StandInModuleList(_AttrHolder):
    _pickled_name = "torch.nn.modules.container.ModuleList"


class _ThnnBackendPlaceholder(metaclass=_FrozenClass):
    """What `torch.nn.backends.thnn._get_thnn_function_backend()` returns here: nothing usable."""

    def __repr__(self) -> str:
        return "<thnn backend placeholder>"


def _get_thnn_function_backend(*args, **kwargs):
    if args or kwargs:
        raise UnsafePickleError("_get_thnn_function_backend called with arguments")
    return _ThnnBackendPlaceholder()


class _VariableFunctionsPlaceholder(metaclass=_FrozenClass):
    """Stands in for `torch._C._VariableFunctions`; only `_safe_getattr` may read names from it."""

    __slots__ = ()  # no state a pickle could set on the shared instance


_VARIABLE_FUNCTIONS = _VariableFunctionsPlaceholder()


@dataclass(frozen=True)
class Nonlinearity:
    name: str


# (object, attribute) pairs `getattr` may resolve.
_ALLOWED_GETATTR = {"tanh", "relu"}


def _safe_getattr(obj, name, *default):
    if obj is _VARIABLE_FUNCTIONS and isinstance(name, str) and name in _ALLOWED_GETATTR and not default:
        return Nonlinearity(name)
    raise UnsafePickleError(f"getattr({type(obj).__name__}, {name!r}) is not on the allow-list")


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise UnsafePickleError("_rebuild_tensor_v2 got something other than a deserialised storage")
    size, stride, offset = tuple(int(s) for s in size), tuple(int(s) for s in stride), int(storage_offset)
    if any(s < 0 for s in size) or any(s < 0 for s in stride) or offset < 0:
        raise UnsafePickleError("_rebuild_tensor_v2 with negative size/stride/offset")
    if size:
        last = offset + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else offset
        if last >= storage.size:
            raise UnsafePickleError("_rebuild_tensor_v2 view runs past its storage")
    flat_index = offset + sum(np.ix_(*[np.arange(n) * s for n, s in zip(size, stride)])) if size else offset
    return np.array(storage[flat_index], copy=True)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    if not isinstance(data, np.ndarray):
        raise UnsafePickleError("_rebuild_parameter got something other than a tensor")
    return data


_TORCH_TO_NUMPY = {"float32": np.float32, "float64": np.float64, "int64": np.int64, "int32": np.int32,
                   "float16": np.float16, "uint8": np.uint8, "int8": np.int8, "int16": np.int16, "bool": np.bool_}


def _load_from_bytes(b):
    """A nested legacy torch-serialised storage: read with torch's restricted (weights_only) unpickler."""
    if not isinstance(b, (bytes, bytearray)):
        raise UnsafePickleError("_load_from_bytes got something other than bytes")
    import torch  # local: torch is only needed for the policy files

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            storage = torch.load(io.BytesIO(bytes(b)), weights_only=True, map_location="cpu")
            dtype_name = str(storage.dtype).replace("torch.", "")
            if dtype_name not in _TORCH_TO_NUMPY:
                raise UnsafePickleError(f"unsupported storage dtype {storage.dtype}")
            values = storage.tolist()
    except UnsafePickleError:
        raise
    except Exception as exc:  # torch's restricted unpickler refused it, or it is not a storage at all
        raise UnsafePickleError(f"nested torch storage refused by torch.load(weights_only=True): {exc}") from None
    return np.asarray(values, dtype=_TORCH_TO_NUMPY[dtype_name])


def _np_module():
    try:
        from numpy._core import multiarray  # numpy 2
    except ImportError:  # pragma: no cover - numpy 1
        from numpy.core import multiarray
    return multiarray


def _checked_dtype(*args, **kwargs):
    dt = np.dtype(*args, **kwargs)
    if dt.hasobject:
        raise UnsafePickleError(f"numpy object dtype {dt} is not allowed")
    return dt


def _np_reconstruct(subtype, shape, dtype_code):
    if subtype is not _NumpyNdarrayStandIn:
        raise UnsafePickleError(f"numpy _reconstruct of {subtype!r} is not allowed")
    return _np_module()._reconstruct(np.ndarray, shape, dtype_code)


def _np_scalar(dtype, *args):
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise UnsafePickleError("numpy scalar of an object dtype is not allowed")
    if not args or not isinstance(args[0], (bytes, bytearray)):
        raise UnsafePickleError("numpy scalar without a raw byte payload is not allowed")
    return _np_module().scalar(dtype, *args)


class _NumpyNdarrayStandIn(metaclass=_FrozenClass):
    """`numpy.ndarray` named in a pickle: only usable as the subtype argument of `_reconstruct`."""


_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy.core.multiarray", "scalar"): _np_scalar,
    ("numpy._core.multiarray", "scalar"): _np_scalar,
    ("numpy", "ndarray"): _NumpyNdarrayStandIn,  # only accepted as the subtype argument of _reconstruct
    ("numpy", "dtype"): _checked_dtype,
}

_POLICY_GLOBALS = {
    **_NUMPY_GLOBALS,
    ("mjrl.policies.gaussian_mlp", "MLP"): StandInMLP,
    ("mjrl.utils.fc_network", "FCNetwork"): StandInFCNetwork,
    ("torch.nn.modules.linear", "Linear"): StandInLinear,
    ("torch.nn.modules.container", "ModuleList"): StandInModuleList,
    ("torch.nn.backends.thnn", "_get_thnn_function_backend"): _get_thnn_function_backend,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch.storage", "_load_from_bytes"): _load_from_bytes,
    ("torch._C", "_VariableFunctions"): _VARIABLE_FUNCTIONS,
    ("builtins", "getattr"): _safe_getattr,
    ("collections", "OrderedDict"): OrderedDict,
}


class AllowListUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals of `allowed` (mapped to stand-ins) and refuses everything else."""

    def __init__(self, file, allowed: dict, source: str = "<stream>"):
        super().__init__(file)
        self._allowed = allowed
        self._source = source

    def find_class(self, module, name):
        try:
            return self._allowed[(module, name)]
        except (KeyError, TypeError):
            raise UnsafePickleError(
                f"{self._source}: refusing global {module}.{name} (not on the allow-list of this loader)"
            ) from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self._source}: persistent ids are not allowed")


def restricted_load(data: bytes, allowed: dict, source: str):
    try:
        return AllowListUnpickler(io.BytesIO(data), allowed, source).load()
    except UnsafePickleError as exc:
        msg = str(exc)
        raise UnsafePickleError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    except Exception as exc:  # truncated / modified stream, wrong opcode arguments, ...
        raise UnsafePickleError(f"{source}: not a readable policy/demo pickle ({type(exc).__name__}: {exc})") from None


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


def sha256_of(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
