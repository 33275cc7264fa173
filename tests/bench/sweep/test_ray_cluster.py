"""Sweeps on a Ray cluster whose nodes share no disk: two nodes on this machine, each with its own home directory
(``DEXBENCH_HOME``, hence its own checkpoint folder), and a driver with a third. A smoke sweep gives the cells the
local executor gives; a worker node killed mid-sweep loses only its jobs in flight, and the resumed sweep finishes
with every cell equal to the local run's.

The training data is a read-only input every node reads from one path, as the installed code is; models, cells and
run folders are what must not be shared, and are not. The nodes run with token authentication, as Ray requires."""
from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.diagnostics.compare_records import differences
from bench.sweep.store import Store
from tests import REPO_ROOT
from tests.bench.sweep.test_sweep import data_root  # noqa: F401 - the 4-episode door set fixture

ray = pytest.importorskip("ray")
RAY = Path(sys.executable).with_name("ray")
ARGS = ["table1", "--preset", "smoke", "--methods", "diffuser,decision_diffuser", "--tasks", "door_open30,door_open90",
        "--quiet", "--no-render", "--threads", "1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """A head node and worker nodes started with ``ray start --block``, each in its own session and home."""

    def __init__(self, root: Path, token: str):
        self.root, self.port = root, _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token, "OMP_NUM_THREADS": "1",
                    "RAY_USAGE_STATS_ENABLED": "0"}
        self.nodes: dict[str, subprocess.Popen] = {}

    def start(self, name: str, head: bool = False) -> None:
        home = self.root / name
        home.mkdir(parents=True, exist_ok=True)
        cmd = [str(RAY), "start", "--block", "--num-cpus", "1", "--disable-usage-stats"]
        cmd += ["--head", "--port", str(self.port), "--include-dashboard", "false"] if head else \
            ["--address", self.address]
        env = {**self.env, "DEXBENCH_HOME": str(home), "HOME": str(home)}
        self.nodes[name] = subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, stdout=open(home / "node.log", "ab"),
                                            stderr=subprocess.STDOUT, start_new_session=True)

    def wait_for(self, alive: int, timeout: float = 120.0) -> None:
        code = ("import ray,sys; ray.init(address=sys.argv[1], logging_level='ERROR', log_to_driver=False); "
                "print(sum(n['Alive'] for n in ray.nodes()))")
        t0 = time.time()
        while time.time() - t0 < timeout:
            p = subprocess.run([sys.executable, "-c", code, self.address], env=self.env, capture_output=True,
                               text=True, timeout=60)
            if p.returncode == 0 and p.stdout.strip().splitlines()[-1:] == [str(alive)]:
                return
            time.sleep(2)
        raise TimeoutError(f"the cluster did not reach {alive} live nodes")

    def kill(self, name: str) -> None:
        os.killpg(self.nodes[name].pid, signal.SIGKILL)
        self.nodes[name].wait()

    def stop(self) -> None:
        for p in self.nodes.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.nodes.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path / "nodes", secrets.token_hex(16))
    c.start("head", head=True)
    c.start("worker")
    try:
        c.wait_for(2)
        yield c
    finally:
        c.stop()


def _sweep(args, tmp, home, env, data_root, check=True, **popen):
    cmd = [sys.executable, "-m", "bench.sweep", *args, "--store", str(tmp / "store"), "--data-root", str(data_root),
           "--out", str(tmp / "out")]
    env = {**env, "DEXBENCH_HOME": str(home)}
    if popen:
        return subprocess.Popen(cmd, env=env, cwd=REPO_ROOT, **popen)
    p = subprocess.run(cmd, env=env, cwd=REPO_ROOT, capture_output=True, text=True, timeout=900)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


def _cells(store_dir: Path) -> dict:
    store = Store(store_dir)
    return {k: store.get(k) for k in store.keys()}


def _assert_same_cells(ours: dict, ref: dict) -> None:
    assert ours.keys() == ref.keys() and ours
    for k in ref:
        assert ours[k]["summary"]["success_rate"] == ref[k]["summary"]["success_rate"], k
        assert ours[k]["summary"]["ghost_l2"] == ref[k]["summary"]["ghost_l2"], k
        assert not differences(ours[k], ref[k]), (k, differences(ours[k], ref[k]))


@pytest.fixture(scope="module")
def local_cells(tmp_path_factory, data_root):
    tmp = tmp_path_factory.mktemp("local")
    _sweep([*ARGS, "--workers", "1"], tmp, tmp / "home", {**os.environ, "OMP_NUM_THREADS": "1"}, data_root)
    return _cells(tmp / "store")


def test_cluster_without_shared_disk_gives_the_local_cells(cluster, local_cells, data_root, tmp_path):
    driver = tmp_path / "driver"
    _sweep([*ARGS, "--executor", "ray", "--ray-address", cluster.address, "--workers", "2"], tmp_path, driver,
           cluster.env, data_root)
    _assert_same_cells(_cells(tmp_path / "store"), local_cells)
    # the driver holds every model (it trained none itself), and each node only what it ran
    models = {p.parent.name for p in (driver / "checkpoints").glob("*/TRAINED.json")}
    assert len(models) == 2
    node_models = [{p.parent.name for p in (cluster.root / n / "checkpoints").glob("*/TRAINED.json")}
                   for n in ("head", "worker")]
    assert set().union(*node_models) == models and all(node_models), node_models


def test_a_killed_node_loses_only_its_jobs_in_flight(cluster, local_cells, data_root, tmp_path):
    driver = tmp_path / "driver"
    args = [*ARGS, "--executor", "ray", "--ray-address", cluster.address, "--workers", "2"]
    sweep = _sweep(args, tmp_path, driver, cluster.env, data_root, stdout=subprocess.DEVNULL,
                   stderr=open(tmp_path / "sweep1.log", "w"))
    store = tmp_path / "store"
    t0 = time.time()
    while not any(store.glob("cells/*/*.json")) and sweep.poll() is None and time.time() - t0 < 600:
        time.sleep(0.2)
    cluster.kill("worker")  # mid-sweep: the first cell is in, the others are queued or running
    sweep.wait(timeout=600)
    kept = _cells(store)
    assert kept and len(kept) <= len(local_cells)
    for k, rec in kept.items():  # what was stored before and after the kill is whole and right
        assert not differences(rec, local_cells[k])
    cluster.start("worker")
    cluster.wait_for(2)
    p = _sweep(args, tmp_path, driver, cluster.env, data_root)
    _assert_same_cells(_cells(store), local_cells)
    assert f"{len(local_cells)}/{len(local_cells)} cells done ({len(local_cells) - len(kept)} this run" in p.stdout
