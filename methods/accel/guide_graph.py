"""A guide's reward and gradient as one captured graph, run without autograd (the ``"graph"`` guide backend).

Why: one DexHandDiff guide step is a few hundred small ops forward and backward on a ``(B, H, D)`` plan. At batch 1
on a CPU, the autograd engine and Python dispatch cost more than the arithmetic: 2.3-4 ms a step, of which the
dynamics model's matrix products are about 0.6 ms. Here ``torch.func.grad_and_value`` of the reward is traced by
``make_fx`` into one graph of ATen ops (forward and backward), which ``torch.jit.trace`` + ``freeze`` then runs
without Python: 2-3x faster per guide step on this CPU (``bench.perf.guide_cost``).

Bitwise on the CPU: the graph holds the ATen kernels autograd would call, in the same order. Two details keep it so:

* TorchScript's graph optimiser rewrites ``addmm`` as ``mm`` + ``add``, which rounds differently. Graphs are
  traced, frozen and run under ``torch.jit.optimized_execution(False)``, which keeps every op as recorded.
* The tracer cannot record ``native_batch_norm_backward`` (an argument type it does not support). Its eval-mode
  case is the only one a guide meets (plans run the dynamics model in eval mode). It is replaced by the formula the
  CPU kernel evaluates, ``grad * float(1 / sqrt(double(running_var) + eps)) * weight``.

Safety:

* Tracing runs on fake tensors, so Python control flow that depends on tensor values raises instead of baking in
  one branch.
* A new graph is used only after it has reproduced the eager reward and gradient bit for bit on the input it was
  captured from.
* Anything that fails runs eagerly for that input signature, with one warning.
* Captured graphs hold the values of every tensor the function closes over. The caller's ``state_key`` (weights'
  versions and storages, the guide's settings) must change whenever those do; then the graphs are captured anew.

CUDA tensors always take the eager path: the bitwise check is made for the CPU kernels only.
"""
from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterable

import torch

from methods.accel.denoiser import GraphCache, tensor_meta, tensors_key
from methods.backbone.hooks import Guidance

BACKENDS = ("graph", "eager")
DEFAULT_BACKEND = "graph"  # unless `methods.accel.accelerate(guide=...)` (bench.run/sweep --guide-backend) says


def default_backend() -> str:
    return DEFAULT_BACKEND


def check_backend(name: str | None) -> str:
    name = default_backend() if name is None else name
    if name not in BACKENDS:
        raise ValueError(f"unknown guide backend {name!r}; valid: {', '.join(BACKENDS)}")
    return name


def module_tensors(modules: Iterable[torch.nn.Module | None]) -> list[torch.Tensor]:
    """The parameters and buffers of ``modules`` (None entries skipped), for ``tensors_key``."""
    return [t for m in modules if m is not None for t in (*m.parameters(), *m.buffers())]


def _eval_batch_norm_backward(grad_out, inp, weight, running_mean, running_var, save_mean, save_invstd, train, eps,
                              output_mask):
    if train or running_var is None or grad_out.dim() != 2 or output_mask[1] or output_mask[2]:
        raise NotImplementedError("only the input gradient of an eval-mode BatchNorm1d on (N, C) is captured")
    grad_in = grad_out * (1.0 / torch.sqrt(running_var.double() + eps)).to(grad_out.dtype)
    return (grad_in * weight if weight is not None else grad_in), None, None


_DECOMPOSITIONS = {torch.ops.aten.native_batch_norm_backward.default: _eval_batch_norm_backward}


def eager_value_and_grad(fn: Callable, x: torch.Tensor, args: tuple) -> tuple[torch.Tensor, ...]:
    """``(*fn(x, *args), d fn(x, *args)[0].sum() / dx)`` with autograd: the reference the graphs must match."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        outs = fn(xg, *args)
        (grad,) = torch.autograd.grad(outs[0].sum(), xg, allow_unused=True)
    return (*(o.detach() for o in outs), torch.zeros_like(x) if grad is None else grad)


def capture(fn: Callable, x: torch.Tensor, args: tuple):
    """A frozen TorchScript graph ``(x, *args) -> (*fn(x, *args), gradient of fn(...)[0].sum() w.r.t. x)``."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def value_and_grad(x, *args):
        def total(x):
            outs = fn(x, *args)
            return outs[0].sum(), outs

        grad, (_, outs) = torch.func.grad_and_value(total, has_aux=True)(x)
        return (*outs, grad)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # _allow_non_fake_inputs: the tensors fn closes over (weights, normalisers) enter as real constants
        gm = make_fx(value_and_grad, tracing_mode="fake", decomposition_table=_DECOMPOSITIONS,
                     _allow_non_fake_inputs=True)(x, *args)
        with torch.jit.optimized_execution(False):
            return torch.jit.freeze(torch.jit.trace(gm, (x, *args), check_trace=False).eval())


class GuideGraphs:
    """Captured graphs of guide functions, one per (input signature, caller's state key)."""

    def __init__(self, name: str = "guide", max_graphs: int = 16):
        self.name = name
        self._graphs = GraphCache(max_graphs)

    def __getstate__(self):  # copies and pickles carry no graphs
        return {**self.__dict__, "_graphs": GraphCache(self._graphs.max_graphs)}

    def __len__(self) -> int:
        return len(self._graphs)

    def __call__(self, fn: Callable, x: torch.Tensor, args: tuple, state_key) -> tuple[torch.Tensor, ...] | None:
        """``(*fn(x, *args), grad)`` from the graph for this signature, capturing it on first use; None where the
        caller should run eagerly (a CUDA input, or a function that cannot be captured bit for bit)."""
        if x.device.type != "cpu":
            return None
        key = (tensor_meta(x), tuple(tensor_meta(a) for a in args), state_key)
        if key in self._graphs.failed:
            return None
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._new_graph(key, fn, x, args)
            if graph is None:
                return None
        with torch.jit.optimized_execution(False):
            return tuple(graph(x, *args))

    def _new_graph(self, key, fn, x, args):
        try:
            graph = capture(fn, x, args)
            with torch.jit.optimized_execution(False):
                got = tuple(graph(x, *args))
            want = eager_value_and_grad(fn, x, args)
            if len(got) != len(want) or not all(torch.equal(a, b) for a, b in zip(got, want)):
                raise RuntimeError("the captured graph does not reproduce the eager reward and gradient bit for bit")
        except Exception as e:  # noqa: BLE001 - any guide the capture cannot handle runs eagerly
            first_line = str(e).splitlines()[0] if str(e) else ""
            self._graphs.refuse(key, f"guide backend 'graph' ({self.name}): capturing the guide failed "
                                     f"({type(e).__name__}: {first_line}); running it eagerly", stacklevel=4)
            return None
        return self._graphs.add(key, graph)


class GraphGuide:
    """The ``"graph"`` backend as a ``GaussianDiffusion`` guide wrapper: each sampling call's ``Guidance`` with a
    ``pure`` reward gets a ``value_and_grad`` running that reward's captured graph (None, hence autograd, where
    ``pure`` gives None or the capture fails). A copy of it (a copied planner) starts with no graphs.

    The weights' key is read once per sampling call: a plan changes no weight, and reading every tensor's version
    on each guide step costs more than it is worth."""

    def __init__(self, name: str = "guide"):
        self.graphs = GuideGraphs(name=name)

    def __call__(self, guidance: Guidance) -> Guidance:
        if guidance.pure is None or guidance.value_and_grad is not None:
            return guidance
        graphs, weights = self.graphs, {}

        def value_and_grad(x: torch.Tensor, ctx):
            reward = guidance.pure(x, ctx)
            if reward is None:
                return None
            ids = tuple(id(m) for m in reward.modules)
            if ids not in weights:
                weights[ids] = tensors_key(module_tensors(reward.modules))
            out = graphs(reward.fn, x, reward.args, (reward.key, weights[ids]))
            if out is None:
                return None
            if reward.on_aux is not None:
                reward.on_aux(tuple(out[1:-1]))
            return out[0], out[-1]

        return dataclasses.replace(guidance, value_and_grad=value_and_grad)


__all__ = ["BACKENDS", "DEFAULT_BACKEND", "GuideGraphs", "capture", "check_backend", "default_backend",
           "eager_value_and_grad", "GraphGuide", "module_tensors", "tensors_key"]
