"""The allow-list unpickler for the hand_dapg pickles (untrusted input).

Every global a stream names is mapped to a harmless stand-in defined here, and any other global is refused with
`UnsafePickleError` before anything is called. The torch tensors inside the policy pickles are nested legacy
torch-serialised blobs; those are read with `torch.load(..., weights_only=True)` (torch's own restricted unpickler)
and become numpy arrays. No code from a file is ever executed. `data_collection.dapg` uses it.
"""
from __future__ import annotations

import io
import pickle
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np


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
