"""The catalogue of bad input (docs/reliability.md): each case through the user-facing command, one clear line,
a non-zero exit, no traceback, and nothing written where results, checkpoints or datasets go."""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))
DOOR_ID = "dexbench/door/dapg-expert-v0"


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """good: a 4-episode door set; foreign: a pen set filed under the door's id (another env's dimensions)."""
    from data_collection import adroit

    base = tmp_path_factory.mktemp("reliability")
    good, foreign = base / "good", base / "foreign"
    adroit.build_dapg("door", episodes=4, seed=0, root=good, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    adroit.build_dapg("pen", episodes=2, seed=0, root=foreign, dapg_dir=DAPG_DIR, workers=1, chunk_size=2,
                      progress=False, dataset_id=DOOR_ID)
    return {"good": good, "foreign": foreign, "base": base}


def _copy_good(roots, tmp: Path) -> Path:
    dst = tmp / "data"
    shutil.copytree(roots["good"], dst)
    return dst


def _hdf5(root: Path) -> Path:
    return next(root.glob("**/main_data.hdf5"))


def _truncate(roots, tmp):
    root = _copy_good(roots, tmp)
    f = _hdf5(root)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    return root


def _garble(roots, tmp):
    root = _copy_good(roots, tmp)
    _hdf5(root).write_bytes(os.urandom(4096))
    return root


def _guide(tmp: Path, body: str) -> str:
    p = tmp / "guide.py"
    p.write_text(body)
    return str(p)


GUIDE_HEAD = "import torch\n\ndef guidance_fn(self, normed_obs, normed_actions, dyn_model=None, " \
             "without_normalizer=False, **kwargs):\n"


def _cpu_only_torch() -> bool:
    import torch

    return torch.version.cuda is None and getattr(torch.version, "hip", None) is None


@dataclass
class Case:
    id: str
    command: str  # bench.run | bench.sweep | data_collection.adroit | data_collection.block | bench.report.render
    expect: str  # a piece of the one error line
    args: Callable = lambda roots, tmp: []  # -> argv (after the common ones)


RUN = ["--preset", "smoke", "--threads", "1"]
CASES = [
    Case("unknown-method", "bench.run", "unknown method 'magic'; valid methods: diffuser",
         lambda r, t: ["--method", "magic", "--task", "door_open30"]),
    Case("unknown-task", "bench.run", "unknown task 'door_open300'",
         lambda r, t: ["--method", "diffuser", "--task", "door_open300"]),
    Case("unknown-preset", "bench.run", "unknown preset 'huge'; valid presets: smoke",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--preset", "huge"]),
    Case("unknown-sampler", "bench.run", "unknown sampler 'euler'; valid samplers: ddpm",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--sampler", "euler"]),
    Case("zero-steps", "bench.run", "--steps must be positive",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--steps", "0"]),
    Case("negative-seeds", "bench.run", "--seeds must be positive",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--seeds", "-3"]),
    Case("too-many-seeds", "bench.run", "--seeds must be at most 998",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--seeds", "5000"]),
    Case("set-training-field", "bench.run", "--set horizon: changes the trained model; sampling-time settings",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--set", "horizon=16"]),
    Case("set-field-the-training-depends-on", "bench.run", "--set guide: changes the trained model of dexhanddiff",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--set", "guide=inpaint"]),
    Case("set-unknown-field", "bench.run", "--set magic: is not a setting of diffuser",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--set", "magic=1"]),
    Case("door-angle-out-of-range", "bench.run", "door_open@170",
         lambda r, t: ["--method", "diffuser", "--task", "door_open@170"]),
    Case("missing-dataset", "bench.run", "build one offline with `python -m data_collection.adroit",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--data-root", str(t / "empty")]),
    Case("truncated-dataset", "bench.run", "main_data.hdf5",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--data-root", str(_truncate(r, t))]),
    Case("corrupt-dataset", "bench.run", "main_data.hdf5",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--data-root", str(_garble(r, t))]),
    Case("dataset-of-another-env", "bench.run", "expected (T+1, 39)",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--data-root", str(r["foreign"])]),
    Case("guide-does-not-parse", "bench.run", "refused",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide",
                       _guide(t, GUIDE_HEAD + "    return (\n")]),
    Case("guide-file-access", "bench.run", "'open' is not allowed",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide",
                       _guide(t, GUIDE_HEAD + "    open('/etc/passwd')\n    return normed_obs.sum((1, 2))\n")]),
    Case("guide-network-access", "bench.run", "import of 'socket' is not allowed",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide",
                       _guide(t, "import socket\n" + GUIDE_HEAD + "    return normed_obs.sum((1, 2))\n")]),
    Case("guide-process-access", "bench.run", "import of 'subprocess' is not allowed",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide",
                       _guide(t, GUIDE_HEAD + "    import subprocess\n    return normed_obs.sum((1, 2))\n")]),
    Case("guide-dunder-escape", "bench.run", "not allowed",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide",
                       _guide(t, GUIDE_HEAD + "    x = normed_obs.__class__.__base__\n    return normed_obs.sum((1, 2))\n")]),
    Case("guide-wrong-shape", "bench.run", "guidance file",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--data-root", str(r["good"]), "--guide",
                       _guide(t, GUIDE_HEAD + "    return normed_obs.sum()\n")]),
    Case("guide-for-a-method-without-guidance", "bench.run", "takes no guide file",
         lambda r, t: ["--method", "diffusion_policy", "--task", "door_open30", "--guide",
                       _guide(t, GUIDE_HEAD + "    return normed_obs.sum((1, 2))\n")]),
    Case("missing-guide-file", "bench.run", "no such file",
         lambda r, t: ["--method", "dexhanddiff", "--task", "door_open30", "--guide", str(t / "nope.py")]),
    Case("no-cuda", "bench.run", "--device cuda: this torch" if _cpu_only_torch() else "--device cuda: torch has CUDA",
         lambda r, t: ["--method", "diffuser", "--task", "door_open30", "--device", "cuda"]),
    Case("unknown-table", "bench.sweep", "unknown table 'table9'; valid tables: table1",
         lambda r, t: ["table9"]),
    Case("unknown-executor", "bench.sweep", "unknown executor 'slurm'",
         lambda r, t: ["table1", "--executor", "slurm", "--methods", "diffuser", "--tasks", "door_open30",
                       "--data-root", str(r["good"])]),
    Case("unreachable-ray", "bench.sweep", "cannot start or reach a Ray cluster at 127.0.0.1:1",
         lambda r, t: ["table1", "--executor", "ray", "--ray-address", "127.0.0.1:1", "--methods", "diffuser",
                       "--tasks", "door_open30", "--data-root", str(r["good"])]),
    Case("adroit-unknown-task", "data_collection.adroit", "valid",
         lambda r, t: ["--task", "juggle", "--episodes", "2"]),
    Case("adroit-overwrite-without-force", "data_collection.adroit", "--force",
         lambda r, t: ["--task", "door", "--episodes", "5", "--out", str(_copy_good(r, t)), "--dapg-dir", DAPG_DIR]),
    Case("tampered-policy-pickle", "data_collection.adroit", "",
         lambda r, t: ["--task", "door", "--episodes", "2", "--out", str(t / "out"), "--dapg-dir",
                       str(_tampered_dapg(t))]),
    Case("block-unknown-config", "data_collection.block", "unknown config 'huge'; valid: fast",
         lambda r, t: ["train", "--config", "huge", "--run-dir", str(t / "run")]),
    Case("block-init-from-not-a-checkpoint", "data_collection.block", "not a complete checkpoint folder",
         lambda r, t: ["train", "--config", "tiny", "--run-dir", str(t / "run"), "--init-from", str(t / "nothing")]),
    Case("block-collect-without-expert", "data_collection.block", "data_collection.block train",
         lambda r, t: ["collect", "--episodes", "2", "--policy", str(t / "none.safetensors"), "--out", str(t / "o")]),
]


def _tampered_dapg(tmp: Path) -> Path:
    """A copy of the DAPG folder whose door policy pickle has been changed (a byte flipped in the middle)."""
    src = Path(DAPG_DIR)
    dst = tmp / "hand_dapg"
    shutil.copytree(src, dst)
    pol = next(p for p in dst.glob("**/*door*") if p.suffix == ".pickle")
    data = bytearray(pol.read_bytes())
    data[len(data) // 2] ^= 0xFF
    pol.write_bytes(bytes(data))
    return dst


def _main(command: str):
    import importlib

    mod = importlib.import_module(command + ".__main__" if command == "data_collection.block" else command)
    return mod.main


def _snapshot(path: Path) -> set:
    return {p.relative_to(path) for p in path.rglob("*")} if path.exists() else set()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_clear_line_and_changes_nothing(case, roots, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DEXBENCH_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    argv = list(case.args(roots, tmp_path))
    if case.command == "bench.run":
        argv = ["--data-root", str(roots["good"]), *RUN, *argv] if "--data-root" not in argv else [*RUN, *argv]
        argv += ["--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out")]
    if case.command == "bench.sweep":
        argv += ["--store", str(tmp_path / "store"), "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "tables")]
    watched = [tmp_path / d for d in ("ckpt", "out", "store", "tables", "home", "minari")]
    before = {p: _snapshot(p) for p in watched}
    data_before = {p: p.stat().st_mtime_ns for p in tmp_path.glob("data/**/main_data.hdf5")}
    code = _main(case.command)(argv)
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip() and not l.startswith(("door_open", "reward"))]
    assert code not in (0, None), f"{case.id}: exit {code}\n{err}"
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{case.id}: {lines!r}"
    assert case.expect in lines[0], f"{case.id}: {lines[0]}"
    for p in watched:
        grown = {x for x in _snapshot(p) - before[p] if not str(x).endswith(".lock")}
        assert not grown or p.name == "home", f"{case.id} wrote {sorted(map(str, grown))[:3]} under {p.name}"
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("data/**/main_data.hdf5")} == data_before


def test_the_catalogue_has_at_least_20_cases_and_is_documented():
    doc = (REPO / "docs" / "reliability.md").read_text()
    assert len(CASES) >= 20
    missing = [c.id for c in CASES if f"`{c.id}`" not in doc]
    assert not missing, f"cases not in docs/reliability.md: {missing}"
