"""Inference backends for the denoiser: how `GaussianDiffusion` runs its network while sampling.

At batch 1 the temporal U-Net is overhead-bound, not FLOP-bound: one eager forward issues ~1400 ATen calls
through ~100 Python module calls, and at horizon 8 the Python side costs about as much as the arithmetic.

* ``"eager"``    -- the plain module.
* ``"jit"``      -- (default) `torch.jit.trace` + `torch.jit.freeze` of the module, one graph per input signature
  (shapes, dtypes, device, which of cond / cond_mask are given). It runs the same ATen kernels in the same order
  without the Python dispatch, so its outputs equal eager's bit for bit on the CPU
  (tests/methods/accel/test_denoiser.py checks this for every sampler); it is 1.5-1.8x faster per forward on this
  CPU. Frozen graphs hold copies of the weights,
  so the cache is keyed by every parameter's storage and version counter: an optimiser step, `load_state_dict`,
  an EMA swap or `.to()` retraces instead of running stale weights (checked once per sampling loop, inside
  `TracedDenoiser.fixed_weights`, else on every call). A module that cannot be traced falls back to eager with one
  warning.
* ``"gemm"``     -- the ``"jit"`` graph of the U-Net run time-major, every convolution one matrix product of its
  input windows and its pre-transposed weight (`methods.accel.time_major.TimeMajorUnet`, frozen: the product MKL
  does fast on these CPUs, taps that only read zero padding left out, no activation transposed); other denoisers get their
  wide, short convolutions rewritten alone. A different summation order, so plans match eager to float rounding
  (~1e-6), not bit for bit: a named option, not the default.
* ``"inductor"`` -- `torch.compile` with weight freezing (fused C++ kernels; minutes of compilation per shape,
  float-tolerance equal, not bitwise).

Only eval mode with gradients off uses a backend other than eager (training and x_t-targeted guidance need the
graph); nothing here enters the state dict. `methods.accel.accelerate` installs one on a planner's diffusion.
"""
from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator

import torch
from torch import nn

BACKENDS = ("eager", "jit", "gemm", "inductor")
BITWISE_BACKENDS = ("eager", "jit")  # the backends whose plans are bitwise the eager module's
DEFAULT_BACKEND = "jit"  # what `methods.accel.accelerate` installs unless told otherwise (bench.run/sweep --denoiser)


def default_backend() -> str:
    return DEFAULT_BACKEND


class GraphCache(dict):
    """Compiled graphs by input signature: at most ``max_graphs`` (the oldest is dropped first), plus the
    signatures that could not be compiled (they run eagerly; the warning is given once)."""

    def __init__(self, max_graphs: int = 16):
        super().__init__()
        self.max_graphs = int(max_graphs)
        self.failed: set = set()

    def add(self, key, graph):
        if len(self) >= self.max_graphs:
            self.pop(next(iter(self)))
        self[key] = graph
        return graph

    def refuse(self, key, message: str, stacklevel: int = 2) -> None:
        warnings.warn(message, RuntimeWarning, stacklevel=stacklevel + 1)
        self.failed.add(key)


class _Signature(nn.Module):
    """Fixes which optional inputs are passed, so one trace has a fixed positional signature."""

    def __init__(self, model: nn.Module, with_cond: bool, with_mask: bool):
        super().__init__()
        self.model, self.with_cond, self.with_mask = model, with_cond, with_mask

    def forward(self, x, t, *extra):
        if self.with_cond and self.with_mask:
            return self.model(x, t, cond=extra[0], cond_mask=extra[1])
        if self.with_cond:
            return self.model(x, t, cond=extra[0])
        return self.model(x, t)


def tensor_meta(v: torch.Tensor | None):
    """What a traced graph is specialised on: shape, dtype and device (None stays None)."""
    return None if v is None else (tuple(v.shape), v.dtype, v.device.type, v.device.index)


def tensors_key(tensors: list[torch.Tensor]) -> tuple:
    """Changes whenever one of ``tensors`` is updated in place, or replaced or moved (new storage): a frozen graph
    holding their values is then stale."""
    return len(tensors), sum(t._version for t in tensors), tuple(t.data_ptr() for t in tensors)


class TracedDenoiser:
    """Callable like the module (``(x, t, cond=None, cond_mask=None)``), running cached frozen traces."""

    def __init__(self, model: nn.Module, max_graphs: int = 16, rewrite=None, name: str = "jit"):
        self.model = model
        self.rewrite = rewrite  # module -> module applied to the traced copy (None: trace the module itself)
        self.name = name
        self._graphs = GraphCache(max_graphs)
        self._weights_key = None
        self._tensors: list[torch.Tensor] | None = None  # the module's parameters and buffers, listed once
        self._fixed = 0  # depth of `fixed_weights` blocks

    def __getstate__(self):  # copies and pickles carry the module, not its compiled graphs
        return {**self.__dict__, "_graphs": GraphCache(self._graphs.max_graphs), "_weights_key": None,
                "_tensors": None, "_fixed": 0}

    def _weights(self) -> tuple:
        if self._tensors is None:
            self._tensors = list(self.model.parameters()) + list(self.model.buffers())
        return tensors_key(self._tensors)

    def _check_weights(self) -> None:
        weights = self._weights()
        if weights != self._weights_key:  # new weights: every frozen graph is stale
            self._graphs.clear()
            self._weights_key = weights

    @contextlib.contextmanager
    def fixed_weights(self) -> Iterator[None]:
        """Inside the block the weights are checked once, on entry, instead of on every call: the check reads every
        parameter's version and storage, about 0.15-0.2 ms a call for the paper's U-Net once a forward has pushed
        them out of the cache. For a sampling loop, which does not change the weights."""
        self._check_weights()
        self._fixed += 1
        try:
            yield
        finally:
            self._fixed -= 1

    def __call__(self, x: torch.Tensor, t, cond: torch.Tensor | None = None,
                 cond_mask: torch.Tensor | None = None) -> torch.Tensor:
        if not isinstance(t, torch.Tensor):
            t = torch.as_tensor(t, device=x.device)
        if t.ndim == 0:
            t = t.expand(x.shape[0])
        if cond_mask is not None and not isinstance(cond_mask, torch.Tensor):
            cond_mask = torch.as_tensor(cond_mask, device=x.device)
        if not self._fixed:
            self._check_weights()
        key = (tensor_meta(x), tensor_meta(t), tensor_meta(cond), tensor_meta(cond_mask))
        args = (x, t) + tuple(v for v in (cond, cond_mask) if v is not None)
        if key in self._graphs.failed:
            return self.model(x, t, cond=cond, cond_mask=cond_mask) if cond is not None else self.model(x, t)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._trace(key, args, cond is not None, cond_mask is not None)
            if graph is None:
                return self.__call__(x, t, cond, cond_mask)
        return graph(*args)

    def _trace(self, key, args, with_cond: bool, with_mask: bool):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                module = self.model if self.rewrite is None else self.rewrite(self.model)
                traced = torch.jit.trace(_Signature(module, with_cond, with_mask).eval(), args,
                                         check_trace=False)
                graph = torch.jit.freeze(traced)
        except Exception as e:  # noqa: BLE001 - any module the tracer cannot handle runs eagerly
            self._graphs.refuse(key, f"denoiser backend {self.name!r}: tracing {type(self.model).__name__} failed "
                                     f"({e}); running it eagerly", stacklevel=3)
            return None
        return self._graphs.add(key, graph)


def make_backend(name: str, model: nn.Module):
    """The callable for backend ``name`` (None: run the module itself)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown denoiser backend {name!r}; valid: {', '.join(BACKENDS)}")
    if name == "eager":
        return None
    if name == "jit":
        return TracedDenoiser(model)
    if name == "gemm":
        from methods.accel.gemm_conv import gemm_rewrite

        return TracedDenoiser(model, rewrite=gemm_rewrite, name="gemm")
    return torch.compile(model, dynamic=False, options={"freezing": True})


__all__ = ["BACKENDS", "BITWISE_BACKENDS", "DEFAULT_BACKEND", "GraphCache", "TracedDenoiser", "default_backend",
           "make_backend", "tensor_meta", "tensors_key"]
