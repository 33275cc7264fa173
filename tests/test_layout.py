"""The package layering the README promises, checked on every import statement (lazy ones inside functions too):
``methods/`` imports nothing of ``bench/``; the speed layer ``methods/accel/`` is imported by no planner, backbone
or guidance module (only the loops that run planners apply it); ``bench/perf/`` is imported by nothing outside it
but the tests; and no two modules import each other, directly or around a longer loop. An import counts the package
``__init__`` files it executes too: ``import a.b.c`` runs ``a/__init__`` and ``a/b/__init__`` (those of the importer's
own packages excepted, which run before it), so a cycle through a package's re-exports is a cycle."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("bench", "methods", "data_collection")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}


def _packages_above(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports (``from a import b`` counts ``a.b`` where that is a module), with the
    packages whose ``__init__`` each import executes."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # `import a.b.c` of a name inside a module: the module
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    already_running = _packages_above(name) | {name}
    return out | {p for t in out for p in _packages_above(t) if p in known and p not in already_running}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {n: _imports(n, p, known) for n, p in mods.items()}


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_methods_import_nothing_of_bench():
    bad = {n: sorted(t for t in ts if _within(t, "bench")) for n, ts in _graph().items() if _within(n, "methods")}
    assert not {n: ts for n, ts in bad.items() if ts}


def test_only_the_loops_import_the_speed_layer():
    users = {n for n, ts in _graph().items() if any(_within(t, "methods.accel") for t in ts)}
    core = {n for n in users if _within(n, "methods") and not _within(n, "methods.accel")}
    assert not core, f"planner/backbone modules import methods.accel: {sorted(core)}"
    assert "bench.evaluation.cell" in users, "the harness applies the speed layer"


def test_nothing_imports_the_timing_package():
    bad = {n for n, ts in _graph().items() if not _within(n, "bench.perf") and any(_within(t, "bench.perf") for t in ts)}
    assert not bad, sorted(bad)


def test_the_report_never_imports_the_sweep():
    """The report reads cells from the store (``bench.store``, keyed by ``bench.cells``); only the sweep runs them."""
    bad = {n: sorted(t for t in ts if _within(t, "bench.sweep")) for n, ts in _graph().items()
           if _within(n, "bench.report")}
    assert not {n: ts for n, ts in bad.items() if ts}


def test_package_inits_count(tmp_path):
    """``import a.b.c`` and ``from a.b import c`` reach ``a`` and ``a.b``; a module inside ``a`` does not reach
    ``a``."""
    known = {"a", "a.b", "a.b.c", "a.d", "x"}
    (tmp_path / "x.py").write_text("import a.b.c\n")
    (tmp_path / "y.py").write_text("from a.b import c\n")
    (tmp_path / "d.py").write_text("from a.b import c\n")
    assert _imports("x", tmp_path / "x.py", known) == {"a", "a.b", "a.b.c"}
    assert _imports("y", tmp_path / "y.py", known) == {"a", "a.b", "a.b.c"}
    assert _imports("a.d", tmp_path / "d.py", known) == {"a.b", "a.b.c"}


def test_no_import_cycles():
    graph = _graph()
    # Tarjan's strongly connected components, iteratively: any component of two or more modules is a cycle
    index, low, on_stack, stack, cycles, counter = {}, {}, set(), [], [], [0]

    def visit(root):
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        comp.append(m)
                        if m == node:
                            break
                    if len(comp) > 1:
                        cycles.append(sorted(comp))
            elif nxt not in index:
                index[nxt] = low[nxt] = counter[0]
                counter[0] += 1
                stack.append(nxt)
                on_stack.add(nxt)
                work.append((nxt, iter(sorted(graph[nxt]))))
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])

    for n in sorted(graph):
        if n not in index:
            visit(n)
    assert not cycles, cycles


def test_results_hold_records_not_scripts():
    """Scripts that made a record live beside the code (``bench/``, ``scripts/``), runnable from the repo root."""
    scripts = sorted(str(p.relative_to(REPO)) for ext in ("*.py", "*.sh") for p in (REPO / "results").rglob(ext))
    assert not scripts, scripts
