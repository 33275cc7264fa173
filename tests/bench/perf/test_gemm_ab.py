"""The gemm A/B benchmark script runs through today's backend API (`methods.accel.accelerate`) and writes its
record with the three backends measured. No timing is asserted."""
from __future__ import annotations

import json
import subprocess
import sys

from tests import REPO_ROOT


def test_gemm_ab_tiny_run_writes_record(tmp_path):
    out = tmp_path / "ab.json"
    cmd = [sys.executable, "-m", "bench.perf.gemm_ab", "--rounds", "1", "--tasks", "door_open90",
           "--episode-steps", "8", "--json", str(out)]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rec = json.loads(out.read_text())
    [cell] = rec["cells"]
    assert cell["task"] == "door_open90"
    for name in ("jit", "gemm", "gemm_layers"):
        assert cell[name]["plan_ms"] > 0 and len(cell[name]["plan_ms_all"]) == 1
