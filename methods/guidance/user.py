"""User / LLM-written guidance files, checked before they run.

A guidance file defines the paper's prototype::

    def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):
        ...  # -> reward tensor (B,), to maximise

``normed_obs`` (B, H, S) and ``normed_actions`` (B, H, A) are the planned trajectory in normalised space (state-only
planners pass inverse-dynamics actions); ``dyn_model(s, a) -> s'`` is the learned dynamics model on normalised
tensors (None if there is none); ``without_normalizer`` is always False (the inputs are normalised; unnormalise with
``self.unnormalize_obs`` / ``self.unnormalize_actions``). Keyword arguments the function names (or all, with
``**kwargs``): ``goal`` (B, G) physical goal vector, ``goal_normed_dims`` / ``goal_normed`` (the goal's state dims
and normalised values from ``problem.goal_inpaint``), ``step`` and ``num_steps`` (the sampling step).
``self`` is a ``GuideSelf``: ``scaling_factors`` (a dict kept for the planning episode, the paper's adaptive
scales), ``problem``, ``horizon``, the (un)normalise helpers and ``field(x, name)`` / ``role(x, role)`` slicers.

The code is untrusted. ``check_guidance_source(source)`` returns every problem found by a static check of the
syntax tree (nothing runs); ``load_guide_file`` refuses a file with any problem (``GuideFileError`` naming file, line
and reason), then executes it in a restricted namespace and validates ``guidance_fn`` on a dummy batch.

The rules the static check enforces are in ``methods.guidance.static_check``.

At run time the code sees ``{"__builtins__": SAFE_BUILTINS}`` plus module *proxies* of torch / numpy / math:
a proxy hands out functions, classes and constants, but a submodule only if it is on ``ALLOWED_SUBMODULES``
(``torch.os``, ``numpy.lib`` ... are refused even if reached by a name the static check missed).
Residual risk (documented, not solved in-process): resource exhaustion through huge tensors; run untrusted files
under OS limits when that matters.
"""
from __future__ import annotations

import inspect
import math
import traceback
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy
import torch

from methods.base import PlanningProblem
from methods.guidance.static_check import (
    ALLOWED_IMPORTS,
    ALLOWED_SUBMODULES,
    DENIED_ATTRIBUTES,
    DENIED_NAMES,
    ENTRY,
    MAX_RANGE,
    GuideFileError,
    GuideProblem,
    check_guidance_source,
)

__all__ = [
    "ALLOWED_IMPORTS",
    "DENIED_ATTRIBUTES",
    "DENIED_NAMES",
    "GuideFileError",
    "GuideProblem",
    "GuideSelf",
    "UserGuide",
    "check_guidance_source",
    "load_guide_file",
    "load_guide_source",
]

# ---------------------------------------------------------------------------------------------------------------
# Restricted execution
# ---------------------------------------------------------------------------------------------------------------
class _ModuleProxy:
    """Read-only view of an allowed module: functions/classes/constants pass, submodules only if allowed."""

    __slots__ = ("_module",)

    def __init__(self, module: types.ModuleType):
        object.__setattr__(self, "_module", module)

    def __getattr__(self, name: str):
        mod = object.__getattribute__(self, "_module")
        if name.startswith("_") or name in DENIED_ATTRIBUTES:
            raise AttributeError(f"{mod.__name__}.{name} is not available to guidance code")
        value = getattr(mod, name)
        if isinstance(value, types.ModuleType):
            if value.__name__ in ALLOWED_SUBMODULES:
                return _ModuleProxy(value)
            raise AttributeError(f"module {value.__name__} is not available to guidance code")
        return value

    def __setattr__(self, name, value):
        raise AttributeError("guidance code cannot modify modules")

    def __repr__(self):
        return f"<module {object.__getattribute__(self, '_module').__name__} (guidance proxy)>"


def _guarded_import(name, globals=None, locals=None, fromlist=(), level=0):  # noqa: A002 - import protocol
    if level or name not in ALLOWED_IMPORTS:
        raise ImportError(f"import of {name!r} is not allowed in guidance code")
    top = __import__(name, fromlist=["_"] if fromlist else [])
    if fromlist:
        return _ModuleProxy(top)
    return _ModuleProxy(__import__(name.partition(".")[0]))


def _bounded_range(*args):
    r = range(*args)
    if len(r) > MAX_RANGE:
        raise ValueError(f"range of {len(r)} items exceeds the guidance limit of {MAX_RANGE}")
    return r


SAFE_BUILTINS: dict[str, Any] = {
    "abs": abs, "all": all, "any": any, "bool": bool, "dict": dict, "enumerate": enumerate, "float": float,
    "int": int, "isinstance": isinstance, "len": len, "list": list, "max": max, "min": min, "print": print,
    "range": _bounded_range, "reversed": reversed, "round": round, "set": set, "slice": slice, "sorted": sorted,
    "str": str, "sum": sum, "tuple": tuple, "zip": zip, "pow": pow, "divmod": divmod, "map": map, "filter": filter,
    "True": True, "False": False, "None": None,
    "ValueError": ValueError, "RuntimeError": RuntimeError, "TypeError": TypeError, "KeyError": KeyError,
    "__import__": _guarded_import,
}


def _namespace() -> dict[str, Any]:
    return {"__builtins__": dict(SAFE_BUILTINS), "__name__": "guidance_file",
            "torch": _ModuleProxy(torch), "np": _ModuleProxy(numpy), "numpy": _ModuleProxy(numpy),
            "math": _ModuleProxy(math)}


def _error_line(exc: BaseException, filename: str) -> int:
    for frame in reversed(traceback.extract_tb(exc.__traceback__)):
        if frame.filename == filename:
            return frame.lineno or 0
    return 0


# ---------------------------------------------------------------------------------------------------------------
# The object passed as ``self`` and the planner-facing wrapper
# ---------------------------------------------------------------------------------------------------------------
class GuideSelf:
    """``self`` of a user guidance function."""

    def __init__(self, problem: PlanningProblem, unnormalize_obs: Callable, unnormalize_actions: Callable,
                 normalize_obs: Callable, normalize_actions: Callable):
        self.scaling_factors: dict[str, Any] = {}
        self.problem = problem
        self.horizon = 0
        self.unnormalize_obs = unnormalize_obs
        self.unnormalize_actions = unnormalize_actions
        self.normalize_obs = normalize_obs
        self.normalize_actions = normalize_actions

    def field(self, x, name: str):
        """``x[..., field]`` for a state field name (keeps the last axis)."""
        start, stop = self.problem.fields[name]
        return x[..., start:stop]

    def role(self, x, role: str):
        """``x[..., dims of role]``."""
        return x[..., self.problem.role_dims(role)]


def _identity(x):
    return x


def _version(t: torch.Tensor) -> int | None:
    """The tensor's in-place version counter (None for inference-mode tensors, which keep none)."""
    try:
        return t._version
    except RuntimeError:
        return None


def _tensor_inputs(normed_obs, normed_actions, kwargs: dict) -> list[tuple[str, torch.Tensor]]:
    """The tensors a guidance call must not modify: (name, tensor)."""
    named = [("normed_obs", normed_obs), ("normed_actions", normed_actions), *sorted(kwargs.items())]
    return [(n, t) for n, t in named if isinstance(t, torch.Tensor)]


@dataclass
class UserGuide:
    """A checked, loaded guidance file. ``reward(view, ...)`` calls ``guidance_fn``; ``validate`` runs the dummy
    batch check. ``reset()`` clears ``scaling_factors`` (a new episode)."""

    filename: str
    fn: Callable
    def_line: int
    accepts: frozenset[str] | None = None  # keyword names guidance_fn takes (None: **kwargs, takes all)
    n_positional: int = 5  # how many of (self, obs, actions, dyn_model, without_normalizer) it takes
    self_obj: GuideSelf | None = field(default=None, repr=False)
    validated_for: str | None = None

    def bind(self, problem: PlanningProblem, *, unnormalize_obs=_identity, unnormalize_actions=_identity,
             normalize_obs=_identity, normalize_actions=_identity) -> "UserGuide":
        self.self_obj = GuideSelf(problem, unnormalize_obs, unnormalize_actions, normalize_obs, normalize_actions)
        return self

    def reset(self) -> None:
        if self.self_obj is not None:
            self.self_obj.scaling_factors = {}

    def _fail(self, reason: str, line: int | None = None) -> GuideFileError:
        return GuideFileError(self.filename, [GuideProblem(self.def_line if line is None else line, 0, reason)])

    def call(self, normed_obs, normed_actions, dyn_model=None, **kwargs) -> torch.Tensor:
        if self.self_obj is None:
            raise RuntimeError("UserGuide.bind(problem, ...) must be called before use")
        self.self_obj.horizon = normed_obs.shape[1]
        if self.accepts is not None:
            kwargs = {k: v for k, v in kwargs.items() if k in self.accepts}
        inputs = _tensor_inputs(normed_obs, normed_actions, kwargs)
        versions = [_version(t) for _, t in inputs]
        try:
            args = (self.self_obj, normed_obs, normed_actions, dyn_model, False)[: self.n_positional]
            out = self.fn(*args, **kwargs)
        except GuideFileError:
            raise
        except Exception as e:  # noqa: BLE001 - any failure of untrusted code is reported with its line
            raise self._fail(f"{ENTRY} raised {type(e).__name__}: {e}", _error_line(e, self.filename)) from e
        changed = [name for (name, t), v in zip(inputs, versions) if _version(t) != v]
        if changed:
            raise self._fail(f"{ENTRY} modified its input(s) {', '.join(changed)} in place "
                             "(guidance must build new tensors, never write into the planner's)")
        return out

    def validate(self, problem: PlanningProblem, *, horizon: int = 8, batch: int = 3,
                 dyn_model: Callable | None = None, grad_wrt: str = "either", calls: int = 1,
                 device: torch.device | str = "cpu", **kwargs) -> None:
        """Run ``guidance_fn`` on a dummy normalised batch: must return a finite ``(batch,)`` float tensor that
        is differentiable w.r.t. the planned states and/or actions (finite gradient), and leave its inputs
        unchanged (values and version counters). ``grad_wrt="both"`` (LLM-written files) is stricter: the gradient
        w.r.t. the states must be non-zero and the actions must be part of the graph (their gradient may be zero
        on the dummy batch, e.g. a phase-gated dynamics term). ``calls`` > 1 evaluates it again with the scaling
        factors the earlier calls set (the cached path of adaptive scales). ``goal`` defaults to zeros and
        ``goal_normed_dims`` / ``goal_normed`` to ``problem.goal_inpaint(goal)`` (the planner always passes
        them). The scaling factors it sets are discarded. ``device``: where the dummy batch lives (the planner's
        device, so a guide that calls ``dyn_model`` meets the model's weights there)."""
        if grad_wrt not in ("either", "both"):
            raise ValueError(f"grad_wrt must be 'either' or 'both', got {grad_wrt!r}")
        if self.self_obj is None:
            self.bind(problem)
        g = torch.Generator().manual_seed(0)
        s = (torch.rand(batch, horizon, problem.obs_dim, generator=g) * 2 - 1).to(device).requires_grad_(True)
        a = (torch.rand(batch, horizon, problem.action_dim, generator=g) * 2 - 1).to(device).requires_grad_(True)
        if dyn_model is None:
            def dyn_model(states, actions):  # a stand-in with the real model's signature
                return states + 0.0 * actions.sum(-1, keepdim=True)
        kwargs.setdefault("goal", torch.zeros(batch, problem.goal_dim, device=device))
        if "goal_normed_dims" not in kwargs or "goal_normed" not in kwargs:  # the planner always passes them
            try:
                dims, values = problem.goal_inpaint(kwargs["goal"])
                kwargs.setdefault("goal_normed_dims", [int(d) for d in dims])
                kwargs.setdefault("goal_normed", torch.as_tensor(values).detach().clone())
            except Exception:  # noqa: BLE001 - a problem without a usable goal_inpaint: leave them out
                pass
        saved = dict(self.self_obj.scaling_factors)
        try:
            for _ in range(max(1, int(calls))):
                self._validate_once(s, a, dyn_model, batch, grad_wrt, kwargs)
        finally:
            self.self_obj.scaling_factors = saved
        self.validated_for = problem.task_id

    def _validate_once(self, s, a, dyn_model, batch: int, grad_wrt: str, kwargs: dict) -> None:
        inputs = _tensor_inputs(s, a, kwargs)
        before = [t.detach().clone() for _, t in inputs]
        with torch.enable_grad():
            out = self.call(s, a, dyn_model, step=0, num_steps=1, **kwargs)
            changed = [name for (name, t), b in zip(inputs, before) if not torch.equal(t.detach(), b)]
            if changed:
                raise self._fail(f"{ENTRY} modified its input(s) {', '.join(changed)} in place "
                                 "(guidance must build new tensors, never write into the planner's)")
            if not isinstance(out, torch.Tensor):
                raise self._fail(f"{ENTRY} must return a torch.Tensor of shape ({batch},), "
                                 f"got {type(out).__name__}")
            if out.ndim == 0 or tuple(out.shape) != (batch,):
                raise self._fail(f"{ENTRY} must return one reward per batch item, shape ({batch},); "
                                 f"got {tuple(out.shape)}")
            if not out.is_floating_point():
                raise self._fail(f"{ENTRY} must return a floating-point tensor, got {out.dtype}")
            if not torch.isfinite(out).all():
                raise self._fail(f"{ENTRY} returned non-finite rewards on the validation batch")
            if not out.requires_grad:
                raise self._fail(f"{ENTRY} output is not differentiable w.r.t. normed_obs / normed_actions "
                                 "(detached, converted to numpy/Python, or constant)")
            gs, ga = torch.autograd.grad(out.sum(), [s, a], allow_unused=True)
        grads = [x for x in (gs, ga) if x is not None]
        if not grads:
            raise self._fail(f"{ENTRY} output does not depend on normed_obs or normed_actions")
        if not all(torch.isfinite(x).all() for x in grads):
            raise self._fail(f"{ENTRY} has a non-finite gradient on the validation batch")
        if grad_wrt == "both":
            if gs is None or not bool((gs != 0).any()):
                raise self._fail(f"{ENTRY} output is not differentiable w.r.t. normed_obs (the planned states): "
                                 "its gradient w.r.t. the states is zero or missing")
            if ga is None:
                raise self._fail(f"{ENTRY} output is not differentiable w.r.t. normed_actions: the actions are "
                                 "not part of the computation (use them, e.g. through dyn_model, without "
                                 "detaching or branching on tensor values)")


def load_guide_source(source: str, filename: str = "<guidance>") -> UserGuide:
    """Check, then execute ``source`` in the restricted namespace; returns an unbound ``UserGuide``."""
    problems = check_guidance_source(source, filename)
    if problems:
        raise GuideFileError(filename, problems)
    ns = _namespace()
    try:
        code = compile(source, filename, "exec", dont_inherit=True)
        exec(code, ns)  # noqa: S102 - the source passed the allow-list check; restricted builtins
    except Exception as e:  # noqa: BLE001
        raise GuideFileError(filename, [GuideProblem(_error_line(e, filename), 0,
                                                     f"loading failed: {type(e).__name__}: {e}")]) from e
    fn = ns.get(ENTRY)
    if not isinstance(fn, types.FunctionType):
        raise GuideFileError(filename, [GuideProblem(1, 0, f"{ENTRY} is not a function after loading")])
    params = inspect.signature(fn).parameters
    P = inspect.Parameter
    positional = [n for n, p in params.items() if p.kind in (P.POSITIONAL_ONLY, P.POSITIONAL_OR_KEYWORD)]
    n_pos = 5 if any(p.kind is P.VAR_POSITIONAL for p in params.values()) else min(len(positional), 5)
    takes_all = any(p.kind is P.VAR_KEYWORD for p in params.values())
    accepts = None if takes_all else frozenset(positional[5:]) | frozenset(
        n for n, p in params.items() if p.kind is P.KEYWORD_ONLY)
    return UserGuide(filename, fn, fn.__code__.co_firstlineno, accepts, n_pos)


def load_guide_file(path: str | Path, problem: PlanningProblem | None = None, **validate_kwargs) -> UserGuide:
    """Read, check, load and (given a problem) validate a guidance file. Raises ``GuideFileError``."""
    path = Path(path)
    try:
        source = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise GuideFileError(str(path), [GuideProblem(0, 0, f"cannot read the file: {e}")]) from e
    guide = load_guide_source(source, str(path))
    if problem is not None:
        guide.bind(problem)
        guide.validate(problem, **validate_kwargs)
    return guide
