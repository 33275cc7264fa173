"""The static check of user / LLM-written guidance files (``methods.guidance.user`` runs what passes it): every
rule is checked on the syntax tree, nothing is executed.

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
* ``pure=True`` (LLM-written files, ``bench.llm_guidance``) adds the no-in-place rules: no ``.data``, no in-place
  tensor methods (``x.add_()``, ``x.copy_()``...), no ``out=``, no assignment into (or ``+=`` on) a function
  argument or a slice / attribute of one, no assignment to ``self.<attr>`` other than ``self.scaling_factors``.
  Aliases the static check cannot follow (``o = normed_obs.detach(); o[0] = 1``) are caught at run time:
  ``UserGuide.call`` refuses a call that bumped an input tensor's version counter, and ``validate`` also compares
  the inputs' values before and after (writes through a NumPy view bump no counter).
"""
from __future__ import annotations

import ast
import math
import types
from dataclasses import dataclass

import numpy
import torch

__all__ = [
    "ALLOWED_IMPORTS",
    "ALLOWED_SUBMODULES",
    "DENIED_ATTRIBUTES",
    "DENIED_NAMES",
    "ENTRY",
    "GuideFileError",
    "GuideProblem",
    "MAX_INT",
    "MAX_POW_EXPONENT",
    "MAX_RANGE",
    "check_guidance_source",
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
