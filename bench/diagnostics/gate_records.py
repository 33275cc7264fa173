"""The training gates' records: where they are kept beside a model, and the short verdict other records carry.

Kept apart from `bench.diagnostics.gates` (which loads models, data and the harness) so that records, shipped
models and the sweep can read a verdict without importing it.
"""
from __future__ import annotations

import json
from pathlib import Path


def loss_rows(metrics_path: Path, step: int) -> list[list[float]]:
    """``[[step, diffusion loss], ...]`` up to `step` from a run's ``metrics.jsonl`` (empty when there is none)."""
    rows = []
    if Path(metrics_path).is_file():
        for line in Path(metrics_path).read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if r.get("step", 0) <= step and "loss" in r:
                rows.append([int(r["step"]), float(r.get("diffusion_loss", r["loss"]))])
    return rows


GATES_DIR = "gates"


def store_record(run_dir: Path, rec: dict) -> Path:
    path = Path(run_dir) / GATES_DIR / f"step_{int(rec['step']):08d}_{rec['weights']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rec, indent=1) + "\n")
    return path


def stored_verdict(run_dir: Path, step: int, shipped: Path | None = None) -> dict | None:
    """The EMA gates verdict of `step` stored beside a model, or in a shipped model's provenance (None when the
    gates were not run on it), in the short form records carry."""
    if shipped is not None:
        prov = Path(shipped) / "provenance.json"
        got = json.loads(prov.read_text()).get("gates") if prov.is_file() else None
        if got is not None:
            return got
    path = Path(run_dir) / GATES_DIR / f"step_{int(step):08d}_ema.json"
    if not path.is_file():
        return None
    rec = json.loads(path.read_text())
    return {"passes": rec["verdict"]["passes"], "failures": rec["verdict"]["failures"], "step": rec["step"],
            "record": str(path), "per_t": [{k: r.get(k) for k in ("t", "state", "action", "ref_state", "bar")}
                                          for r in rec["errors"]["per_t"]]}
