"""Trained models shipped in the repository, so evaluating a preset's planners needs no training and no dataset.

A machine's disk does not outlive a day's work, and a cpu-preset model costs about an hour of two cores; the models
the committed result tables need are therefore committed, one folder per model key, under
``results/<preset>/models/<key>/``:

    model.safetensors, config.json   a `methods.checkpoint` folder holding only the EMA weights (the planner's whole
                                     state dict: network, normalisers, dynamics model), no optimiser state
    summary.json                     what evaluation needs of the training set (`bench.data.DatasetSummary`: dataset
                                     id and hash, episode count, the ghost-L2 state scale)
    provenance.json                  training steps and compute, machine, commit, the command that exported it

`bench.evaluation.cell.train_or_load` loads a shipped model when the local checkpoint folder has no finished model of that
key; `bench.evaluation.cell.prepare` also finds one when the training dataset is not on this machine at all (by method,
method config, preset and dataset id), and then evaluates with the shipped summary. Export one with
``python -m bench.shipped --method dexhanddiff --task door_open90 --preset cpu --data-source dapg`` after training.
Each file is written once (a later export of the same key is refused unless ``--force``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from methods.provenance import REPO

MAX_FILE_BYTES = 20 * 2**20  # issue 10: at most 20 MB a model
SUMMARY_FILE, PROVENANCE_FILE = "summary.json", "provenance.json"


def shipped_root(preset_name: str) -> Path:
    return REPO / "results" / preset_name / "models"


def _complete(d: Path) -> bool:
    return (d / "config.json").is_file() and (d / SUMMARY_FILE).is_file()


def shipped_model(key: str) -> Path | None:
    """The shipped folder of model `key` (keys are unique across presets), if there is a complete one."""
    hits = [d for d in sorted((REPO / "results").glob(f"*/models/{key}")) if _complete(d)]
    return hits[0] if hits else None


def shipped_step(key: str) -> int | None:
    """The training step of shipped model `key` (None: none shipped, or its config.json does not parse)."""
    d = shipped_model(key)
    try:
        return None if d is None else int(json.loads((d / "config.json").read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def load_summary(folder: Path):
    from bench.data import DatasetSummary

    d = json.loads((folder / SUMMARY_FILE).read_text())
    return DatasetSummary(d["dataset_id"], d["dataset_hash"], int(d["n_episodes"]),
                          np.asarray(d["state_scale"], dtype=np.float64), float(d["floor"]))


def find_by_identity(preset, meta_without_data, family: str) -> Path | None:
    """A shipped model of this method, training config and preset trained on `family`'s data (any dataset id
    and hash): for machines without the dataset. None when there is none; an error when two would match."""
    from methods.checkpoint import CheckpointError, to_jsonable

    want = {"method_id": meta_without_data.method_id, "method_config": to_jsonable(meta_without_data.method_config),
            "preset": to_jsonable(preset.key())}
    root = shipped_root(preset.name)
    hits = []
    for cfg in sorted(root.glob("*/config.json")) if root.is_dir() else ():
        try:
            c = json.loads(cfg.read_text())
        except (OSError, ValueError) as e:
            raise CheckpointError(f"shipped model {cfg.parent}: {cfg.name} does not parse ({e}); it is truncated or "
                                  f"modified: restore it (git checkout -- {cfg}) or remove the folder") from None
        if not isinstance(c, dict):
            raise CheckpointError(f"shipped model {cfg.parent}: {cfg.name} is not a JSON object; restore it "
                                  f"(git checkout -- {cfg}) or remove the folder")
        if all(c.get(k) == v for k, v in want.items()) and f"/{family}/" in str(c.get("dataset_id")) \
                and _complete(cfg.parent):
            hits.append(cfg.parent)
    if len(hits) > 1:
        raise RuntimeError(f"several shipped models match {want['method_id']} on {family} data: "
                           f"{', '.join(h.name for h in hits)}; build the dataset so its hash decides")
    return hits[0] if hits else None


def load_into(planner, folder: Path, meta) -> int:
    """Load a shipped model's EMA weights into `planner` (sha256 and identity checked); returns its step."""
    from methods.checkpoint import load_checkpoint

    ck = load_checkpoint(folder, expected=meta, map_location=next(planner.parameters()).device)
    planner.load_state_dict(ck.group("ema"))
    return ck.step


def export(prep, *, command: str | None = None, force: bool = False, compute_note: str | None = None) -> Path:
    """Write the trained model of `prep` (a `bench.evaluation.cell.Prepared`, trained to its preset's steps) as a shipped
    folder; returns it. `compute_note`: how it was trained (threads, what shared the machine), for the record."""

    from bench.data import summarize
    from methods.provenance import git_commit, machine
    from methods.checkpoint import checkpoint_at, load_checkpoint, save_checkpoint

    steps = prep.preset.train.steps
    src = checkpoint_at(prep.run_dir, steps)
    ck = load_checkpoint(src, expected=prep.meta)
    out = shipped_root(prep.preset.name) / prep.model_key
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists (shipped files are written once; --force replaces it)")
    save_checkpoint(out, {"ema": ck.group("ema")}, prep.meta, step=ck.step)
    summary = prep.data if not hasattr(prep.data, "observations") else summarize(prep.data)
    (out / SUMMARY_FILE).write_text(json.dumps({
        "dataset_id": summary.dataset_id, "dataset_hash": summary.dataset_hash, "n_episodes": summary.n_episodes,
        "state_scale": [float(v) for v in summary.state_scale], "floor": summary.floor,
        "obs_key": prep.task.layout.obs_key}, indent=1) + "\n")
    trained = {}
    marker = prep.run_dir / "TRAINED.json"
    if marker.is_file():  # the run's last finished training: its record only if that is the exported step
        trained = {k: v for k, v in json.loads(marker.read_text()).items() if k != "meta"}
        if trained.get("step") != ck.step:
            trained = {"note": f"the run was trained on to step {trained.get('step')}; step {ck.step} is a kept "
                               f"checkpoint of it"}
    from bench.diagnostics.gate_records import loss_rows, stored_verdict

    (out / PROVENANCE_FILE).write_text(json.dumps({
        "method": prep.method, "task_family": prep.task.train_data, "preset": prep.preset.name,
        "train": ck.config.get("train_config") or prep.preset.as_dict()["train"], "step": ck.step,
        "training_run": trained, "compute_note": compute_note,
        "gates": stored_verdict(prep.run_dir, ck.step), "loss_curve": loss_rows(prep.run_dir / "metrics.jsonl",
                                                                                  ck.step),
        "exported_from": str(src), "git": git_commit(), "machine": machine("cpu"), "command": command},
        indent=1, default=str) + "\n")
    big = [f"{p.name} ({p.stat().st_size / 2**20:.1f} MiB)" for p in out.iterdir() if p.stat().st_size > MAX_FILE_BYTES]
    if big:
        raise ValueError(f"{out}: files over {MAX_FILE_BYTES / 2**20:.0f} MiB: {', '.join(big)}")
    return out
