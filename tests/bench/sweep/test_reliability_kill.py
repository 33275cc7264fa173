"""Crashes lose nothing (SIGKILL at random points, then the same command) and the same seed gives the same numbers."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))


def _timed(cmd, **kw) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, **kw)
    assert out.returncode == 0, out.stderr
    return time.perf_counter() - t0


def _kill_at_progress(cmd, progress, targets, seed: int, **kw) -> int:
    """Start `cmd` and SIGKILL it once `progress()` reaches the next of `targets` (plus a random 0-0.3 s, so the
    kill lands anywhere in the work that follows), again for each target; finally let it finish. Returns the number
    of kills. Progress, not a share of a reference run's time: on a shared machine one run can be 1.6x faster than
    the next, and a run that finished before its kill made the test fail."""
    rng = random.Random(seed)
    kills = 0
    for target in targets:
        p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw)
        while p.poll() is None and progress() < target:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))
        if p.poll() is not None:
            assert p.returncode == 0, p.stderr.read()
            return kills
        p.send_signal(signal.SIGKILL)
        p.wait()
        kills += 1
    final = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, **kw)
    assert final.returncode == 0, final.stderr
    return kills


def _checkpointed_step(run_dir: Path) -> int:
    from methods.checkpoint import checkpoint_step

    steps = [checkpoint_step(p) for p in (run_dir / "checkpoints").glob("step_*")]
    return max((s for s in steps if s is not None), default=0)


def _episodes(root: Path):
    from data_collection import minari_io

    ds = minari_io.load_local("dexbench/door/dapg-expert-v0", root)
    return [ds[i] for i in range(ds.total_episodes)]


@pytest.mark.slow
def test_killed_dataset_generation_resumes_to_the_same_dataset(tmp_path):
    def cmd(out):
        return [sys.executable, "-m", "data_collection.adroit", "--task", "door", "--source", "dapg", "--episodes",
                "12", "--chunk-size", "2", "--workers", "1", "--seed", "3", "--dapg-dir", DAPG_DIR, "--out",
                str(out), "--no-progress"]

    _timed(cmd(tmp_path / "ref"))
    kills = _kill_at_progress(cmd(tmp_path / "k"), lambda: sum(1 for _ in (tmp_path / "k").rglob("chunk_*.npz")),
                              targets=(2, 4), seed=1)
    assert kills >= 1
    a, b = _episodes(tmp_path / "ref"), _episodes(tmp_path / "k")
    assert len(a) == len(b) == 12
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.observations, eb.observations)
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.rewards, eb.rewards)


TRAIN_SCRIPT = textwrap.dedent("""
    import sys, torch
    from torch import nn
    torch.set_num_threads(1)
    from methods.checkpoint import CheckpointMeta
    from methods.training import TrainConfig, train
    torch.manual_seed(0)
    data = torch.randn(512, 6)
    class Reg(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(5, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
        def loss(self, batch):
            loss = ((self.net(batch[:, :5]).squeeze(-1) - batch[:, 5]) ** 2).mean()
            return loss, {}
    torch.manual_seed(1)
    cfg = TrainConfig(steps=3000, batch_size=64, lr=1e-3, ema_start_step=0, log_every=100, checkpoint_every=100,
                      keep_checkpoints=2, seed=0, progress=False)
    train(Reg(), data, cfg, sys.argv[1], CheckpointMeta("reg", {}, "toy", "h0"))
""")


@pytest.mark.slow
def test_killed_training_resumes_to_the_same_weights(tmp_path):
    from methods.checkpoint import latest_checkpoint, load_checkpoint

    script = tmp_path / "train_toy.py"
    script.write_text(TRAIN_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    _timed([sys.executable, str(script), str(tmp_path / "ref")], env=env)
    kills = _kill_at_progress([sys.executable, str(script), str(tmp_path / "k")],
                              lambda: _checkpointed_step(tmp_path / "k"), targets=(700, 1600, 2500), seed=2, env=env)
    assert kills >= 2
    a = load_checkpoint(latest_checkpoint(tmp_path / "ref"))
    b = load_checkpoint(latest_checkpoint(tmp_path / "k"))
    assert a.training_state()["step"] == b.training_state()["step"] == 3000
    ta, tb = a.group("model"), b.group("model")
    assert ta.keys() == tb.keys() and all(np.array_equal(ta[k].numpy(), tb[k].numpy()) for k in ta)


def _bench_run(args, tmp: Path, data_root: Path, name: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "bench.run", *args, "--preset", "smoke", "--data-root", str(data_root),
                          "--ckpt-dir", str(tmp / "ckpt"), "--out", str(tmp / name), "--json", "--threads", "1"],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_same_cell_twice_is_bit_identical(tmp_path):
    from data_collection import adroit

    root = tmp_path / "data"
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    args = ["--method", "dexhanddiff", "--task", "door_open30", "--tries", "2", "--seeds", "2"]
    a = _bench_run(args, tmp_path, root, "a")
    b = _bench_run(args, tmp_path, root, "b")
    fields = ("try", "seed", "seed_index", "generator_seed", "success", "steps", "return", "ghost_l2", "goal")
    recs = [[{f: e[f] for f in fields} for e in r["episodes"]] for r in (a, b)]
    assert recs[0] == recs[1], "same cell, same seeds: episode records must be bit-identical"
    seeds = [e["seed"] for e in a["episodes"]]
    assert len(set(seeds)) == 4, "every episode has its own recorded seed"
    t0 = [e for e in a["episodes"] if e["try"] == 0]
    t1 = [e for e in a["episodes"] if e["try"] == 1]
    assert [e["return"] for e in t0] != [e["return"] for e in t1], "other seeds give other episodes"
