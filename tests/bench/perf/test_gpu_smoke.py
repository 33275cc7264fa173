"""`make gpu-smoke` in its CPU mode: every step of the prepared GPU check runs here, so it cannot rot before a GPU
is lent."""
from __future__ import annotations

import json

from bench.perf import gpu_smoke


def test_gpu_smoke_cpu_mode_runs_every_step(tmp_path):
    out = tmp_path / "gpu_smoke_cpu.json"
    assert gpu_smoke.main(["--device", "cpu", "--out", str(out), "--work", str(tmp_path / "work")]) == 0
    rec = json.loads(out.read_text())
    status = {s["step"]: s["status"] for s in rec["steps"]}
    assert status == {"data": "ok", **{s: "ok" for s in gpu_smoke.STEPS}}, rec["steps"]
    detail = {s["step"]: s["detail"] for s in rec["steps"]}
    assert set(detail["methods"]) == set(gpu_smoke.METHODS)
    assert detail["resume"]["bit_identical"] is True  # the CPU promise: N + resume to 2N == 2N steps
    assert detail["resume"]["resumed_from"] == 10
    assert detail["sweep_local"]["cells"] == 1 and detail["sweep_local"]["devices"] == ["cpu"]
    assert detail["sweep_ray"]["cells"] == 1
    assert detail["throughput"]["steps_per_s"] > 0 and detail["throughput"]["batch_size"] == 256
    assert rec["numerics"]["tf32_cudnn"] is False and rec["machine"]  # torch's default is True: the policy ran


def test_gpu_smoke_refuses_cuda_without_a_gpu(capsys):
    import torch

    if torch.cuda.is_available():
        return
    assert gpu_smoke.main(["--device", "cuda"]) == 2
    assert "--device cuda" in capsys.readouterr().err
