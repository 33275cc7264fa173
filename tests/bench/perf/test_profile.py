"""python -m bench.perf.profile_methods with tiny settings writes a JSON record with the documented fields.

No timing is asserted (speed is measured by the benchmark itself, not by tests)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from tests import REPO_ROOT

REPO = REPO_ROOT


def test_profile_methods_tiny_run_writes_json(tmp_path):
    out = tmp_path / "prof.json"
    cmd = [sys.executable, "-m", "bench.perf.profile_methods", "--json", str(out), "--methods", "dexhanddiff",
           "--tasks", "door_open30", "--preset", "smoke", "--train-steps", "2", "--train-warmup", "1",
           "--plan-reps", "1", "--ddpm-steps", "5", "--dpm-steps", "3", "--episodes", "4", "--episode-len", "20"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rec = json.loads(out.read_text())
    assert rec["kind"] == "dexbench.perf.profile_methods" and rec["complete"] is True
    assert rec["torch"]["num_threads"] == 2
    for key in ("commit", "dirty"):
        assert key in rec["git"]
    for key in ("platform", "nproc", "device"):
        assert key in rec["machine"]
    assert "loadavg_1min_before" in rec["load"] and "loadavg_1min_after" in rec["load"]
    assert "bench.perf.profile_methods" in rec["command_line"]
    [cell] = rec["results"]
    assert cell["method"] == "dexhanddiff" and cell["task"] == "door_open30" and "error" not in cell
    assert 0 < cell["params"]["denoiser"] < cell["params"]["total"]
    assert cell["train"]["timed_steps"] == 2 and cell["train"]["steps_per_s"] > 0 and cell["train"]["loss_finite"]
    assert set(cell["plan"]) == {"ddpm_5", "dpmsolver++_3"}
    for p in cell["plan"].values():
        assert p["batch"] == 1 and len(p["plan_ms_all"]) == 1 and p["plan_ms_median"] > 0
        assert p["control_hz_8"] == pytest.approx(8 * p["plan_hz"])
        assert p["horizon"] == cell["plan_horizon"] and p["actions_shape"][:2] == [1, cell["plan_horizon"]]
    assert "dexhanddiff" in proc.stdout and "env stepping excluded" in proc.stdout  # the table is printed
