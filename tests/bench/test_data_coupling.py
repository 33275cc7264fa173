"""bench.diagnostics.data_coupling: the reference's coupling on a door set, without any network."""
from __future__ import annotations

import math

from tests.bench.test_run import data_root  # noqa: F401 - the 4-episode door set fixture


def test_reference_coupling_is_measured_without_a_network(data_root):
    from bench.diagnostics.data_coupling import measure, summary
    from bench.diagnostics.gates import GateConfig

    cfg = GateConfig(windows=64, fit_windows=256)
    rec = measure("dexbench/door/dapg-expert-v0", "dexbench/door/dapg-expert-v0", preset="smoke", data_root=data_root,
                  cfg=cfg)
    rows = rec["coupling"]["per_t"]
    assert len(rows) == len(rec["reference_errors"]) == 5  # the smoke preset's K
    assert all(r["network"] is None and r["ratio"] is None and math.isfinite(r["reference"]) for r in rows)
    errs = [e["state"] for e in rec["reference_errors"]]
    assert errs == sorted(errs)  # the best linear estimate errs more the more noise there is
    assert rec["train_data"]["episodes"] == 4 and "coupling" in summary(rec)
