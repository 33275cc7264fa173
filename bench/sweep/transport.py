"""A trained model as bytes, so it can travel to machines that share no disk with the one that trained it.

A bundle holds what evaluation loads from a finished model folder: the finished-run marker and the whole checkpoint
of the preset's step (config, weights and EMA, and the optimiser and training state the checkpoint's integrity check
lists). The Ray executor
returns one from every training job, the sweep driver writes it into its own checkpoint folder (so the driver's disk
holds every finished model, as its store holds every finished cell) and hands it to the evaluation jobs of that
model through Ray's object store; a job installs it on its node before loading. Installing only writes files; they
are read as any checkpoint is (safetensors weights, allow-listed state).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

class BundleError(RuntimeError):
    pass


def model_bundle(run_dir: Path, step: int) -> dict[str, bytes]:
    """The finished model of ``run_dir`` at ``step`` as ``{relative path: bytes}``."""
    from bench.evaluation.cell import TRAINED_MARKER
    from methods.checkpoint import LATEST_FILE, checkpoint_at

    run_dir = Path(run_dir)
    folder = checkpoint_at(run_dir, step)
    rel = folder.relative_to(run_dir)
    out = {TRAINED_MARKER: (run_dir / TRAINED_MARKER).read_bytes(),
           str(rel.parent / LATEST_FILE): (folder.name + "\n").encode()}
    for path in sorted(folder.iterdir()):
        if path.is_file():
            out[str(rel / path.name)] = path.read_bytes()
    return out


def install_bundle(run_dir: Path, bundle: dict[str, bytes]) -> None:
    """Write ``bundle`` as the model folder ``run_dir`` (replacing an unfinished one), atomically and under the
    model's lock, which loading takes too: a reader sees no finished model or the whole of it. A folder already
    finished at the bundle's step is left as it is."""
    import json

    from bench.evaluation.cell import TRAINED_MARKER, _trained_step, model_lock

    run_dir = Path(run_dir)
    for rel in bundle:
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise BundleError(f"model bundle for {run_dir.name} names a path outside its folder: {rel!r}")
    if TRAINED_MARKER not in bundle:
        raise BundleError(f"model bundle for {run_dir.name} has no {TRAINED_MARKER}")
    try:
        step = int(json.loads(bundle[TRAINED_MARKER])["step"])
    except (ValueError, KeyError, TypeError):
        raise BundleError(f"model bundle for {run_dir.name} has an unreadable {TRAINED_MARKER}") from None
    with model_lock(run_dir):
        if _trained_step(run_dir) == step:
            return
        tmp = run_dir.with_name(run_dir.name + ".incoming")
        shutil.rmtree(tmp, ignore_errors=True)
        for rel, data in bundle.items():
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        if run_dir.exists():
            shutil.rmtree(run_dir)
        os.replace(tmp, run_dir)


__all__ = ["BundleError", "install_bundle", "model_bundle"]
