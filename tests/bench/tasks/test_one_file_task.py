"""A task is one file: a module that declares its family and tasks is registered with no other edit, and the
knowledge of the env families lives in bench/tasks/ only (no env-keyed table elsewhere; data_collection imports
no bench)."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import bench.tasks as tasks
from bench.data import data_task
from bench.evaluation import horizons_for
from bench.problem import planning_problem
from bench.tasks import get_family, get_task, register_module
from methods.registry import get_method
from tests import REPO_ROOT

TOY_FILE = Path(__file__).with_name("toy_reach.py")
FAMILY_NAMES = {f.name for f in tasks.list_families()}
# Dict literals that name a family as a key but are no table about families: (file, the keys)
NOT_FAMILY_TABLES = {("bench/cli.py", ("adroit", "block"))}  # `dexbench data block`: the subcommand's name


@pytest.fixture
def own_registry(monkeypatch):
    """The registry's tables as they are, restored after the test (registering is global)."""
    for name in ("_REGISTRY", "_FAMILIES", "_PARSERS", "_REGISTERED"):
        monkeypatch.setattr(tasks, name, type(getattr(tasks, name))(getattr(tasks, name)))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        if name.endswith("toy_reach"):
            del sys.modules[name]
    if hasattr(tasks, "toy_reach"):  # the import system binds a submodule on its package
        delattr(tasks, "toy_reach")


def _check_toy_task_resolves():
    task = get_task("toy_reach")
    assert task.id == "toy_reach" and task.train_data == "toy_reach" and get_family("toy_reach") is task.family
    assert horizons_for(task) == task.family.horizons and horizons_for(task).plan_horizon == 16
    assert horizons_for(task, train_horizon=8).plan_horizon == 8
    p = planning_problem("toy_reach")
    assert (p.obs_dim, p.action_dim, p.goal_dim, p.cond_dim) == (4, 2, 1, 1)
    assert p.guidance_scale == 100.0 and p.in_hand and p.extras["env"] == "toy_reach"
    assert get_method("cond_dp").resolve(p).id == "diffusion_policy"
    assert data_task(task) is task  # its episodes carry their own goal
    assert "toy_reach" in task.describe() and "toy_reach" in [t.id for t in tasks.list_tasks()]


def test_a_module_given_by_name_registers_its_task(own_registry, monkeypatch):
    monkeypatch.syspath_prepend(str(TOY_FILE.parent))
    with pytest.raises(tasks.UnknownTaskError):
        get_task("toy_reach")
    register_module("toy_reach")
    _check_toy_task_resolves()
    register_module("toy_reach")  # twice: nothing more
    assert [t.id for t in tasks.list_tasks()].count("toy_reach") == 1


def test_a_file_dropped_into_bench_tasks_is_registered(own_registry, monkeypatch, tmp_path):
    """What `bench/tasks/__init__.py` does at import, on a folder that holds a copy of the toy file (the real
    folder is shared by everyone working in this checkout)."""
    shutil.copy(TOY_FILE, tmp_path / "toy_reach.py")
    monkeypatch.setattr(tasks, "__path__", [*tasks.__path__, str(tmp_path)])
    assert tasks.task_module_names(tasks.__path__, "bench.tasks.")[:5] == [
        "bench.tasks." + m for m in tasks.PAPER_MODULES]
    tasks._register_all()
    _check_toy_task_resolves()
    assert get_task("toy_reach").family.problem.__module__ == "bench.tasks.toy_reach"
    assert tasks.task_ids()[:len(tasks.TASK_IDS)] == tasks.TASK_IDS  # the paper's tasks keep their order


def test_the_environment_names_modules_for_other_processes():
    """A sweep worker or `bench.run` in another process finds an out-of-tree task module through
    DEXBENCH_TASK_MODULES."""
    env = {**os.environ, tasks.MODULES_ENV: "toy_reach",
           "PYTHONPATH": os.pathsep.join([str(TOY_FILE.parent), str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "bench.tasks", "--show", "toy_reach"], cwd=REPO_ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("toy_reach: move the point") and "PointNear(tol=0.05)" in out.stdout


# ---------------------------------------------------------------------------------------------------------------
def _imports(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def _source_files(*packages: str):
    for package in packages:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            yield path.relative_to(REPO_ROOT).as_posix(), ast.parse(path.read_text(), filename=str(path))


def test_data_collection_imports_no_bench():
    bad = {f: sorted(m for m in _imports(tree) if m == "bench" or m.startswith("bench."))
           for f, tree in _source_files("data_collection")}
    assert not {f: m for f, m in bad.items() if m}


def _dict_keys(node: ast.AST) -> tuple[str, ...]:
    if isinstance(node, ast.Dict):
        return tuple(k.value for k in node.keys if isinstance(k, ast.Constant) and isinstance(k.value, str))
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
        return tuple(k.arg for k in node.keywords if k.arg)
    return ()


def test_no_table_keyed_by_env_family_outside_bench_tasks():
    """What a family knows is on its `EnvFamily` / `TaskSpec` in bench/tasks/<env>.py, not in a dict elsewhere."""
    found = []
    for f, tree in _source_files("bench", "methods", "data_collection", "scripts"):
        if f.startswith("bench/tasks/"):
            continue
        for node in ast.walk(tree):
            keys = _dict_keys(node)
            if FAMILY_NAMES & set(keys) and (f, keys) not in NOT_FAMILY_TABLES:
                found.append(f"{f}:{node.lineno}: {sorted(FAMILY_NAMES & set(keys))}")
    assert not found
