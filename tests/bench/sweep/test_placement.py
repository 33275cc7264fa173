"""GPU placement of sweep jobs (bench.sweep.placement): the rules, with no GPU needed, and a real Ray cluster that
cannot meet a GPU request refusing it at once instead of waiting forever."""
from __future__ import annotations

import time

import pytest

from bench.sweep import main
from bench.sweep.placement import PlacementError, Placement, check_ray_gpus, cuda_status, resolve

TWO_GPUS = lambda: (2, "")  # noqa: E731
NO_GPU = lambda: (0, "this torch (2.13.0+cpu) is a CPU-only build")  # noqa: E731


def test_cpu_sweeps_keep_one_worker_per_cpu_and_refuse_gpus():
    p = resolve("cpu", "local", workers=None, gpus_per_job=None, cuda=NO_GPU)
    assert p.device == "cpu" and p.workers >= 1 and p.gpus_per_job == 0.0 and p.gpu_ids == ()
    with pytest.raises(PlacementError, match="never use"):
        resolve("cpu", "ray", workers=2, gpus_per_job=1, cuda=NO_GPU)


def test_local_cuda_defaults_to_one_worker_per_gpu_and_pins_them(monkeypatch):
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert resolve("cuda", "local", workers=None, gpus_per_job=None, cuda=TWO_GPUS) == \
        Placement("cuda", 2, 0.0, ("0", "1"))
    # a driver started on GPUs 2 and 3 pins its workers to those, not to the first two cards of the machine
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,3")
    assert resolve("cuda", "local", workers=None, gpus_per_job=None, cuda=TWO_GPUS).gpu_ids == ("2", "3")
    assert resolve("cuda", "local", workers=1, gpus_per_job=None, cuda=TWO_GPUS).workers == 1
    with pytest.raises(PlacementError, match="CPU-only build"):
        resolve("cuda", "local", workers=None, gpus_per_job=None, cuda=NO_GPU)
    with pytest.raises(PlacementError, match="Ray executor"):
        resolve("cuda", "local", workers=None, gpus_per_job=1, cuda=TWO_GPUS)


def test_ray_cuda_jobs_always_ask_for_gpus():
    assert resolve("cuda", "ray", workers=4, gpus_per_job=None, cuda=NO_GPU).gpus_per_job == 1.0
    assert resolve("cuda", "ray", workers=4, gpus_per_job=0.5, cuda=NO_GPU).gpus_per_job == 0.5
    with pytest.raises(PlacementError, match="GPU 0 unaccounted"):
        resolve("cuda", "ray", workers=4, gpus_per_job=0, cuda=NO_GPU)


def test_unmeetable_gpu_requests_are_refused():
    node = lambda gpus, alive=True: {"Alive": alive, "Resources": {"CPU": 8.0, **({"GPU": gpus} if gpus else {})}}  # noqa: E731
    check_ray_gpus([node(2.0)], 1.0)
    check_ray_gpus([node(0)], 0.0)
    with pytest.raises(PlacementError, match="has 0 GPUs"):
        check_ray_gpus([node(0)], 1.0)
    with pytest.raises(PlacementError, match="1 on its best node"):  # 2 GPUs in all, but a task runs on one node
        check_ray_gpus([node(1.0), node(1.0)], 2.0)
    with pytest.raises(PlacementError):
        check_ray_gpus([node(4.0, alive=False)], 1.0)


def test_pool_workers_take_one_gpu_each(monkeypatch):
    """The pool initializer sets each worker's CUDA_VISIBLE_DEVICES from the queue (None leaves it alone)."""
    import queue

    from bench.sweep.executors import _pin_gpu

    q = queue.Queue()
    for g in ("3", None):
        q.put(g)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2,3")
    _pin_gpu(q)
    assert __import__("os").environ["CUDA_VISIBLE_DEVICES"] == "3"
    _pin_gpu(q)
    assert __import__("os").environ["CUDA_VISIBLE_DEVICES"] == "3"


def test_non_default_numerics_get_cells_of_their_own():
    from bench.sweep.plan import numerics_spec

    assert numerics_spec(None) == {} and numerics_spec({"tf32": False, "deterministic": False}) == {}
    assert numerics_spec({"tf32": True}) == {"numerics": {"tf32": True, "deterministic": False}}


def test_this_machine_says_why_it_has_no_cuda():
    n, why = cuda_status()
    if n:
        pytest.skip("this machine has a GPU")
    assert "CPU-only build" in why or "sees no GPU" in why


def test_cli_refuses_cuda_without_a_gpu_before_scheduling(capsys, tmp_path):
    if cuda_status()[0]:
        pytest.skip("this machine has a GPU")
    rc = main(["table1", "--preset", "smoke", "--device", "cuda", "--store", str(tmp_path / "s"), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--device cuda" in err and ("CPU-only" in err or "no GPU" in err)
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").rglob("*.json"))


def test_ray_cluster_without_gpus_refuses_a_gpu_job_at_once(capsys, tmp_path, monkeypatch):
    """A real local Ray cluster (no GPUs): a sweep asking 1 GPU per job ends with one clear line, within seconds
    of Ray starting, instead of leaving its tasks pending and the driver waiting forever."""
    pytest.importorskip("ray")
    monkeypatch.setattr("bench.sweep.placement.cuda_status", NO_GPU)
    t0 = time.perf_counter()
    rc = main(["table1", "--preset", "smoke", "--executor", "ray", "--workers", "1", "--device", "cuda",
               "--gpus-per-job", "1", "--store", str(tmp_path / "s"), "--quiet", "--no-render"])
    assert rc == 2
    assert "asks for 1 GPU(s) but the Ray cluster has 0 GPUs" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 120
