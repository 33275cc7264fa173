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

The rules
---------
* Imports: only ``torch``, ``torch.nn``, ``torch.nn.functional``, ``math``, ``numpy`` (``import numpy as np`` ...).
* Module body: only imports, function definitions, assignments and a docstring (nothing else runs at load time).
* No ``class``, ``global``, ``nonlocal``, ``try``, ``while``, ``yield`` / generators, ``async``/``await``, decorators.
  Loops: ``for`` only; the ``range`` given to the code refuses more than ``MAX_RANGE`` items, other iterables
  (lists, tensors, dicts) are finite, and there is no ``iter`` or generator to build an endless one, so every loop is
  bounded (recursion is bounded by the interpreter's recursion limit). ``try`` is refused so a refusal raised at
  run time cannot be swallowed.
* Names: no ``exec``, ``eval``, ``compile``, ``open``, ``__import__``, ``getattr``/``setattr``/``delattr``,
  ``globals``/``locals``/``vars``, ``type``, ``object``, ``super``, ``dir``, ``input``, ``breakpoint``,
  ``format``, ``iter``..., and no dunder name at all.
* Attributes: none starting with ``_`` (dunders and private internals such as ``torch._C``), none of the file /
  serialisation / process / import / introspection names (``load``, ``save``, ``fromfile``, ``tofile``, ``memmap``,
  ``hub``, ``utils``, ``jit``, ``ops``, ``os``, ``sys``, ``subprocess``, ``f_back``, ``gi_frame``, ``format``, ...:
  ``DENIED_ATTRIBUTES``).
* Constant bombs: ``**`` with an integer exponent above 64 or a power tower, integer literals above 10**9.
* ``pure=True`` (LLM-written files, ``methods.llm_guidance``) adds the no-in-place rules: no ``.data``, no in-place
  tensor methods (``x.add_()``, ``x.copy_()``...), no ``out=``, no assignment into (or ``+=`` on) a function
  argument or a slice / attribute of one, no assignment to ``self.<attr>`` other than ``self.scaling_factors``.
  Aliases the static check cannot follow (``o = normed_obs.detach(); o[0] = 1``) are caught at run time:
  ``UserGuide.call`` refuses a call that bumped an input tensor's version counter, and ``validate`` also compares
  the inputs' values before and after (writes through a NumPy view bump no counter).

At run time the code sees ``{"__builtins__": SAFE_BUILTINS}`` plus module *proxies* of torch / numpy / math:
a proxy hands out functions, classes and constants, but a submodule only if it is on ``ALLOWED_SUBMODULES``
(``torch.os``, ``numpy.lib`` ... are refused even if reached by a name the static check missed).
Residual risk (documented, not solved in-process): resource exhaustion through huge tensors; run untrusted files
under OS limits when that matters.
"""
from __future__ import annotations

import ast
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

ENTRY = "guidance_fn"
MAX_RANGE = 100_000
MAX_INT = 10**9
MAX_POW_EXPONENT = 64
ALLOWED_IMPORTS = frozenset({"torch", "torch.nn", "torch.nn.functional", "math", "numpy"})
ALLOWED_SUBMODULES = frozenset({
    "torch", "torch.nn", "torch.nn.functional", "torch.linalg", "torch.fft", "torch.special", "torch.autograd",
    "torch.nn.init", "math", "numpy", "numpy.linalg", "numpy.fft", "numpy.random",
})
DENIED_NAMES = frozenset({
    "exec", "eval", "compile", "open", "__import__", "getattr", "setattr", "delattr", "hasattr", "globals",
    "locals", "vars", "type", "object", "super", "dir", "input", "breakpoint", "help", "exit", "quit",
    "memoryview", "classmethod", "staticmethod", "property", "format", "iter", "next", "id", "callable",
    "__builtins__", "__loader__", "__spec__", "reload", "importlib", "os", "sys", "subprocess", "builtins",
})
DENIED_ATTRIBUTES = frozenset({
    # file I/O and (de)serialisation
    "load", "loads", "save", "savez", "savez_compressed", "savetxt", "loadtxt", "genfromtxt", "fromfile",
    "tofile", "fromregex", "memmap", "from_file", "dump", "dumps", "open", "DataSource", "load_library",
    "load_state_dict", "storage", "untyped_storage", "share_memory_",
    # modules / subsystems that load code, spawn processes or touch the file system
    "hub", "utils", "jit", "package", "serialization", "ops", "library", "classes", "compile", "compiler", "fx",
    "export", "onnx", "distributed", "multiprocessing", "cpp_extension", "testing", "lib", "ctypeslib", "f2py",
    "distutils", "backends", "cuda", "mps", "os", "sys", "subprocess", "shutil", "socket", "pathlib", "io",
    "builtins", "importlib", "ctypes", "pickle", "marshal", "inspect", "platform", "signal", "threading",
    "tempfile", "glob", "urllib", "http", "types", "gc", "code", "runpy", "warnings", "logging",
    # introspection that leads back to frames / globals / builtins, and format-string attribute walks
    "mro", "f_back", "f_globals", "f_locals", "f_builtins", "f_code", "gi_frame", "gi_code", "cr_frame",
    "ag_frame", "tb_frame", "tb_next", "func_globals", "format", "format_map",
    # global state
    "manual_seed", "seed", "set_rng_state", "set_default_dtype", "set_default_device", "set_default_tensor_type",
    "set_num_threads", "set_num_interop_threads", "set_grad_enabled", "set_printoptions",
})
_REFUSED_NODES = {
    ast.ClassDef: "class definitions are not allowed",
    ast.AsyncFunctionDef: "async functions are not allowed",
    ast.AsyncFor: "async loops are not allowed",
    ast.AsyncWith: "async with is not allowed",
    ast.Await: "await is not allowed",
    ast.While: "while loops are not allowed (use a for loop over range(); loops must be bounded)",
    ast.Try: "try/except is not allowed (refusals must not be swallowed)",
    ast.Global: "global statements are not allowed",
    ast.Nonlocal: "nonlocal statements are not allowed",
    ast.Yield: "generators (yield) are not allowed",
    ast.YieldFrom: "generators (yield from) are not allowed",
}
if hasattr(ast, "TryStar"):
    _REFUSED_NODES[ast.TryStar] = "try/except* is not allowed"
_TOP_LEVEL = (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.Assign, ast.AnnAssign, ast.Pass)


@dataclass(frozen=True)
class GuideProblem:
    line: int
    col: int
    reason: str

    def format(self, filename: str) -> str:
        return f"{filename}:{self.line}:{self.col}: {self.reason}"


class GuideFileError(ValueError):
    """A guidance file that was refused (static check), failed to load, or failed validation."""

    def __init__(self, filename: str, problems: list[GuideProblem]):
        self.filename = str(filename)
        self.problems = list(problems)
        first = self.problems[0] if self.problems else GuideProblem(0, 0, "unknown problem")
        self.line, self.reason = first.line, first.reason
        lines = "\n".join("  " + p.format(self.filename) for p in self.problems)
        super().__init__(f"guidance file {self.filename} refused ({len(self.problems)} problem(s)):\n{lines}")


# ---------------------------------------------------------------------------------------------------------------
# Static check
# ---------------------------------------------------------------------------------------------------------------
class _Checker(ast.NodeVisitor):
    def __init__(self, pure: bool = False, entry: str = ENTRY):
        self.problems: list[GuideProblem] = []
        self.pure = pure
        self.entry = entry
        self.params: list[tuple[str, set[str]]] = []  # (self name, argument names) of the enclosing functions

    def bad(self, node: ast.AST, reason: str) -> None:
        self.problems.append(GuideProblem(getattr(node, "lineno", 0), getattr(node, "col_offset", 0), reason))

    def generic_visit(self, node):
        for kind, reason in _REFUSED_NODES.items():
            if isinstance(node, kind):
                self.bad(node, reason)
        super().generic_visit(node)

    def visit_Import(self, node):
        for alias in node.names:
            if alias.name not in ALLOWED_IMPORTS:
                self.bad(node, f"import of {alias.name!r} is not allowed (allowed: {', '.join(sorted(ALLOWED_IMPORTS))})")
        self.generic_visit(node)

    def visit_ImportFrom(self, node):
        mod = node.module or ""
        if node.level or mod not in ALLOWED_IMPORTS:
            self.bad(node, f"import from {'.' * node.level + mod!r} is not allowed "
                           f"(allowed: {', '.join(sorted(ALLOWED_IMPORTS))})")
        for alias in node.names:
            full = f"{mod}.{alias.name}"
            if alias.name == "*":
                self.bad(node, "star imports are not allowed")
            elif alias.name.startswith("_") or alias.name in DENIED_ATTRIBUTES or (
                    full not in ALLOWED_IMPORTS and alias.name in _module_names(mod)):
                self.bad(node, f"importing {full!r} is not allowed")
        self.generic_visit(node)

    def visit_Name(self, node):
        if node.id in DENIED_NAMES:
            self.bad(node, f"use of {node.id!r} is not allowed")
        elif node.id.startswith("__") and node.id.endswith("__"):
            self.bad(node, f"dunder name {node.id!r} is not allowed")
        self.generic_visit(node)

    def visit_Attribute(self, node):
        if node.attr.startswith("_"):
            self.bad(node, f"access to the private or dunder attribute {node.attr!r} is not allowed")
        elif node.attr in DENIED_ATTRIBUTES:
            self.bad(node, f"attribute {node.attr!r} is not allowed (file, process, import or global-state access)")
        elif self.pure and node.attr == "data":
            self.bad(node, "the .data attribute is not allowed (an alias that bypasses autograd; "
                           "use the tensor itself, or .detach() for a constant copy)")
        self.generic_visit(node)

    def _args(self, node) -> tuple[str, set[str]]:
        a = node.args
        pos = [x.arg for x in (*a.posonlyargs, *a.args)]
        names = {x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs, *(v for v in (a.vararg, a.kwarg) if v))}
        is_entry = isinstance(node, ast.FunctionDef) and node.name == self.entry and not self.params
        # the entry's first argument is the GuideSelf; so is a helper's first argument literally named "self"
        return (pos[0] if pos and (is_entry or pos[0] == "self") else ""), names

    def visit_FunctionDef(self, node):
        if node.decorator_list:
            self.bad(node, "decorators are not allowed")
        for arg in [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs,
                    *(a for a in (node.args.vararg, node.args.kwarg) if a is not None)]:
            if arg.arg.startswith("__"):
                self.bad(arg, f"dunder argument name {arg.arg!r} is not allowed")
        self.params.append(self._args(node))
        self.generic_visit(node)
        self.params.pop()

    def visit_Lambda(self, node):
        self.params.append(self._args(node))
        self.generic_visit(node)
        self.params.pop()

    # ---- pure mode: nothing may write into the function's inputs ----
    def visit_Call(self, node):
        if self.pure:
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr.endswith("_") and not f.attr.startswith("_"):
                self.bad(node, f"in-place method .{f.attr}() is not allowed (write y = f(x), not x.{f.attr}(...))")
            for kw in node.keywords:
                if kw.arg == "out":
                    self.bad(kw.value, "out= is not allowed (it writes into an existing tensor in place)")
        self.generic_visit(node)

    def _store(self, target, node, augmented: bool = False) -> None:
        if not self.pure:
            return
        if isinstance(target, (ast.Tuple, ast.List)):
            for t in target.elts:
                self._store(t, node, augmented)
            return
        if isinstance(target, ast.Starred):
            self._store(target.value, node, augmented)
            return
        self_names = {s for s, _ in self.params if s}
        arg_names = set().union(*(n for _, n in self.params)) if self.params else set()
        if isinstance(target, ast.Name):
            if augmented and target.id in arg_names and target.id not in self_names:
                self.bad(node, f"in-place update of the argument {target.id!r} is not allowed "
                               f"(write {target.id} = {target.id} + ..., not {target.id} += ...)")
            return
        chain, root = [], target
        while isinstance(root, (ast.Attribute, ast.Subscript, ast.Call)):
            if isinstance(root, ast.Attribute):
                chain.append(root.attr)
            root = root.func if isinstance(root, ast.Call) else root.value
        if not isinstance(root, ast.Name) or root.id not in arg_names:
            return
        if root.id in self_names:
            if not chain or chain[-1] != "scaling_factors":
                self.bad(node, f"assigning to {ast.unparse(target)} is not allowed "
                               f"(guidance code may only change {root.id}.scaling_factors)")
            return
        self.bad(node, f"assignment into the argument {root.id!r} ({ast.unparse(target)}) is not allowed: "
                       "it modifies the planner's tensors in place; build a new tensor instead")

    def visit_Assign(self, node):
        for t in node.targets:
            self._store(t, node)
        self.generic_visit(node)

    def visit_AugAssign(self, node):
        self._store(node.target, node, augmented=True)
        self.generic_visit(node)

    def visit_AnnAssign(self, node):
        self._store(node.target, node)
        self.generic_visit(node)

    def visit_For(self, node):
        self._store(node.target, node)
        self.generic_visit(node)

    def visit_Delete(self, node):
        for t in node.targets:
            self._store(t, node)
        self.generic_visit(node)

    def visit_Constant(self, node):
        if isinstance(node.value, int) and not isinstance(node.value, bool) and abs(node.value) > MAX_INT:
            self.bad(node, f"integer literal {node.value} is too large (limit {MAX_INT})")
        self.generic_visit(node)

    def visit_BinOp(self, node):
        if isinstance(node.op, ast.Pow):
            exp = node.right
            if isinstance(exp, ast.BinOp) and isinstance(exp.op, ast.Pow):
                self.bad(node, "power towers (a ** b ** c) are not allowed")
            elif isinstance(exp, ast.Constant) and isinstance(exp.value, int) and abs(exp.value) > MAX_POW_EXPONENT:
                self.bad(node, f"integer exponent {exp.value} is too large (limit {MAX_POW_EXPONENT})")
        self.generic_visit(node)


def _module_names(mod: str) -> set[str]:
    """Names in an allowed module that are themselves modules (``from torch import hub`` must be refused)."""
    if mod not in ALLOWED_IMPORTS:
        return set()
    m = {"torch": torch, "torch.nn": torch.nn, "torch.nn.functional": torch.nn.functional, "math": math,
         "numpy": numpy}[mod]
    return {k for k, v in vars(m).items() if isinstance(v, types.ModuleType)}


def check_guidance_source(source: str, filename: str = "<guidance>", *, entry: str = ENTRY,
                          pure: bool = False) -> list[GuideProblem]:
    """Every rule violation of ``source`` (empty list = acceptable). Nothing is executed. ``pure=True`` adds the
    no-in-place rules (module docstring)."""
    try:
        tree = ast.parse(source, filename=filename)
    except SyntaxError as e:
        return [GuideProblem(e.lineno or 0, (e.offset or 1) - 1, f"syntax error: {e.msg}")]
    checker = _Checker(pure=pure, entry=entry)
    for i, stmt in enumerate(tree.body):
        is_doc = i == 0 and isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) \
            and isinstance(stmt.value.value, str)
        if not (is_doc or isinstance(stmt, _TOP_LEVEL)):
            checker.bad(stmt, f"{type(stmt).__name__} statements are not allowed at module level "
                              "(only imports, function definitions and assignments)")
    checker.visit(tree)
    fns = [s for s in tree.body if isinstance(s, ast.FunctionDef) and s.name == entry]
    if not fns:
        checker.problems.append(GuideProblem(1, 0, f"defines no top-level function {entry!r}"))
    else:
        a = fns[-1].args
        if len(a.posonlyargs) + len(a.args) < 3 and a.vararg is None:
            checker.bad(fns[-1], f"{entry} must take (self, normed_obs, normed_actions, ...)")
    return sorted(checker.problems, key=lambda p: (p.line, p.col))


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
                 dyn_model: Callable | None = None, grad_wrt: str = "either", calls: int = 1, **kwargs) -> None:
        """Run ``guidance_fn`` on a dummy normalised batch: must return a finite ``(batch,)`` float tensor that
        is differentiable w.r.t. the planned states and/or actions (finite gradient), and leave its inputs
        unchanged (values and version counters). ``grad_wrt="both"`` (LLM-written files) is stricter: the gradient
        w.r.t. the states must be non-zero and the actions must be part of the graph (their gradient may be zero
        on the dummy batch, e.g. a phase-gated dynamics term). ``calls`` > 1 evaluates it again with the scaling
        factors the earlier calls set (the cached path of adaptive scales). ``goal`` defaults to zeros and
        ``goal_normed_dims`` / ``goal_normed`` to ``problem.goal_inpaint(goal)`` (the planner always passes
        them). The scaling factors it sets are discarded."""
        if grad_wrt not in ("either", "both"):
            raise ValueError(f"grad_wrt must be 'either' or 'both', got {grad_wrt!r}")
        if self.self_obj is None:
            self.bind(problem)
        g = torch.Generator().manual_seed(0)
        s = (torch.rand(batch, horizon, problem.obs_dim, generator=g) * 2 - 1).requires_grad_(True)
        a = (torch.rand(batch, horizon, problem.action_dim, generator=g) * 2 - 1).requires_grad_(True)
        if dyn_model is None:
            def dyn_model(states, actions):  # a stand-in with the real model's signature
                return states + 0.0 * actions.sum(-1, keepdim=True)
        kwargs.setdefault("goal", torch.zeros(batch, problem.goal_dim))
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
