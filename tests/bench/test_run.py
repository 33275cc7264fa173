"""python -m bench.run end to end (subprocess, smoke preset on a tiny door set) and its one-line user errors."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()


def _run(args, home, timeout=300):
    env = {**os.environ, "DEXBENCH_HOME": str(home), "OMP_NUM_THREADS": "1", "DEXBENCH_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", "bench.run", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from data_collection import adroit

    root = tmp_path_factory.mktemp("bench_run_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return root


def _error_line(proc):
    lines = [l for l in proc.stderr.splitlines() if l.strip() and "reward" not in l.lower()]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("method", ["diffuser", "diffusion_policy"])
def test_smoke_run_writes_record_and_reuses_checkpoint(data_root, tmp_path, method):
    pytest.importorskip("methods.registry")
    home, out, ckpt = tmp_path / "home", tmp_path / "out", tmp_path / "ckpt"
    args = ["--method", method, "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
            "--ckpt-dir", str(ckpt), "--out", str(out), "--json"]
    p1 = _run(args, home)
    assert p1.returncode == 0, p1.stderr
    rec = json.loads(p1.stdout)
    assert rec["checkpoint"]["trained"] is True and "trained model" in p1.stderr
    files = list(out.glob("*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text())["summary"] == rec["summary"]
    assert rec["method"] == method and rec["task"] == "door_open30" and rec["preset"]["name"] == "smoke"
    assert len(rec["episodes"]) == 2 and {e["seed"] for e in rec["episodes"]} == {1_000_000, 1_000_001}
    assert rec["git"]["commit"] and rec["machine"]["nproc"] and rec["versions"]["torch"]
    # torch's own default leaves cuDNN on TF32: False here means the policy was applied
    assert rec["numerics"]["tf32_cudnn"] is False and rec["numerics"]["deterministic"] is False
    assert (rec["summary"]["ghost_l2"] is None) == (method == "diffusion_policy")
    assert rec["summary"]["control_hz"] > 0 and rec["wall_s"]["total"] > 0
    assert (ckpt / rec["checkpoint"]["key"] / "TRAINED.json").is_file()

    p2 = _run(args, home)
    assert p2.returncode == 0, p2.stderr
    rec2 = json.loads(p2.stdout)
    assert rec2["checkpoint"]["trained"] is False and rec2["checkpoint"]["key"] == rec["checkpoint"]["key"]
    assert "reused model" in p2.stderr
    strip = lambda eps: [{k: v for k, v in e.items() if not k.startswith("plan_ms")} for e in eps]  # noqa: E731
    assert strip(rec2["episodes"]) == strip(rec["episodes"]), "reloaded model, same seeds -> same episodes"
    assert not (home / "runs").exists(), "--out is honoured (nothing in the default place)"


def test_default_dirs_under_dexbench_home(data_root, tmp_path):
    pytest.importorskip("methods.registry")
    p = _run(["--method", "diffuser", "--task", "door_close", "--data-root", str(data_root), "--seeds", "1",
              "--max-episode-steps", "8"], tmp_path)
    assert p.returncode == 0, p.stderr
    assert "success" in p.stdout and "record:" in p.stdout
    assert len(list((tmp_path / "runs").glob("*.json"))) == 1
    assert len(list((tmp_path / "checkpoints").glob("*/TRAINED.json"))) == 1


@pytest.mark.parametrize("args,expect", [
    (["--method", "nope", "--task", "door_open30"], "valid methods: diffuser"),
    (["--method", "diffuser", "--task", "nope"], "valid ids: door_open30"),
    (["--method", "diffuser", "--task", "door_open30", "--preset", "huge"], "valid presets: smoke, quick, cpu, paper"),
    (["--method", "diffuser", "--task", "door_open30", "--sampler", "euler"], "valid samplers: ddpm, ddim"),
    (["--method", "diffuser", "--task", "door_open30", "--tries", "0"], "--tries must be positive"),
    (["--method", "diffuser", "--task", "door_open30", "--steps", "-1"], "--steps must be positive"),
    (["--method", "diffuser", "--task", "door_open30", "--split", "left"], "valid: test, tune, train_side"),
    (["--method", "diffuser", "--task", "door_open30", "--split", "train_side"], "has no half-side split"),
])
def test_user_errors_one_line_exit_2(tmp_path, args, expect):
    pytest.importorskip("methods.registry")
    line = _error_line(_run(args, tmp_path))
    assert line.startswith("error:") and expect in line


def test_missing_dataset_names_the_build_command(tmp_path):
    pytest.importorskip("methods.registry")
    line = _error_line(_run(["--method", "diffuser", "--task", "hammer_full", "--data-source", "dapg",
                             "--data-root", str(tmp_path / "none")], tmp_path))
    assert "python -m data_collection.adroit --task hammer --source dapg" in line


GOOD_GUIDE = '''import torch


def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):
    hinge = self.unnormalize_obs(normed_obs)[:, :, 28]
    return -torch.mean(torch.abs(hinge - 0.5236), dim=1)
'''


def test_guide_file_is_a_sampling_choice_and_hostile_files_are_refused(data_root, tmp_path):
    pytest.importorskip("methods.registry")
    base = ["--method", "dexhanddiff", "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
            "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"), "--json"]
    plain = _run(base, tmp_path / "home")
    assert plain.returncode == 0, plain.stderr
    good = tmp_path / "guide.py"
    good.write_text(GOOD_GUIDE)
    guided = _run(base + ["--guide", str(good)], tmp_path / "home")
    assert guided.returncode == 0, guided.stderr
    rec, rec_plain = json.loads(guided.stdout), json.loads(plain.stdout)
    # same trained model: a guide file changes sampling only, never the checkpoint
    assert rec["checkpoint"]["key"] == rec_plain["checkpoint"]["key"] and rec["checkpoint"]["trained"] is False
    assert rec["guide_file"]["file"] == str(good.resolve()) and len(rec["guide_file"]["sha256"]) == 64
    assert rec_plain["guide_file"] is None

    marker = tmp_path / "pwned"
    bad = tmp_path / "bad.py"
    bad.write_text(f"import os\nos.system('touch {marker}')\n\n"
                   "def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False):\n"
                   "    return normed_obs.sum()\n")
    line = _error_line(_run(base + ["--guide", str(bad)], tmp_path / "home"))
    assert "import of 'os' is not allowed" in line and not marker.exists()
    line = _error_line(_run(["--method", "diffuser"] + base[2:] + ["--guide", str(good)], tmp_path / "home"))
    assert "takes no guide file" in line


def test_set_overrides_a_sampling_field_and_reuses_the_checkpoint(data_root, tmp_path):
    common = ["--method", "dexhanddiff", "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
              "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"), "--json", "--threads", "1"]
    base = _run(common, tmp_path / "home")
    assert base.returncode == 0, base.stderr
    tuned = _run(common + ["--set", "guidance_scale=5", "--set", "term_weights=[[\"align\", 2.0]]"], tmp_path / "home")
    assert tuned.returncode == 0, tuned.stderr
    a, b = json.loads(base.stdout), json.loads(tuned.stdout)
    assert a["checkpoint"]["key"] == b["checkpoint"]["key"] and b["checkpoint"]["trained"] is False
    assert b["planner_overrides"] == {"guidance_scale": 5, "term_weights": [["align", 2.0]]}
    assert b["planner_config"]["guidance_scale"] == 5 and a["planner_config"]["guidance_scale"] is None


def test_unet_layout_is_a_speed_option_of_the_same_model(data_root, tmp_path):
    """--unet-layout time_major trains through the time-major U-Net path; the model key is the default's, so a
    later run without the flag reuses that model."""
    common = ["--method", "diffuser", "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
              "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"), "--json", "--threads", "1"]
    fast = _run(common + ["--unet-layout", "time_major"], tmp_path / "home")
    assert fast.returncode == 0, fast.stderr
    a = json.loads(fast.stdout)
    assert a["checkpoint"]["trained"] is True and a["preset"]["train"]["unet_layout"] == "time_major"
    plain = _run(common, tmp_path / "home")
    assert plain.returncode == 0, plain.stderr
    b = json.loads(plain.stdout)
    assert b["checkpoint"]["key"] == a["checkpoint"]["key"] and b["checkpoint"]["trained"] is False
    assert b["preset"]["train"]["unet_layout"] == "channels_first"


def test_each_name_is_resolved_once_per_run(data_root, tmp_path, monkeypatch):
    """One bench.run looks up its task, preset and method once (bench.evaluation.run_spec.resolve_run) and builds
    its speed layer once: everything after the command line takes the resolved run."""
    pytest.importorskip("methods.registry")
    import bench.presets
    import bench.tasks
    import methods.accel
    from methods import registry

    from bench import run as bench_run

    calls: dict = {}

    def counting(module, name, key=lambda *a, **k: a[0] if a else None):
        real = getattr(module, name)

        def wrapper(*a, **k):
            calls.setdefault(name, []).append(key(*a, **k))
            return real(*a, **k)

        monkeypatch.setattr(module, name, wrapper)

    counting(bench.tasks, "get_task")
    counting(bench.presets, "get_preset")
    counting(registry, "get_method")
    counting(methods.accel, "accelerate", key=lambda planner, **k: type(planner).__name__)
    monkeypatch.setenv("DEXBENCH_HOME", str(tmp_path / "home"))
    rc = bench_run.main(["--method", "diffuser", "--task", "door_open30", "--preset", "smoke", "--data-root",
                         str(data_root), "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out"),
                         "--threads", "1"])
    assert rc == 0
    assert calls["get_task"].count("door_open30") == 1, calls["get_task"]
    assert calls["get_preset"] == ["smoke"] and calls["get_method"] == ["diffuser"]
    assert len(calls["accelerate"]) == 1, calls["accelerate"]
    rec = json.loads(next((tmp_path / "out").glob("*.json")).read_text())
    assert rec["method"] == "diffuser" and rec["command_line"].startswith("python -m bench.run --method diffuser")


def test_run_is_a_library_function(data_root, tmp_path, monkeypatch):
    """`run(spec, options) -> record`, as docs/planners.md shows it, writes the record the command line writes."""
    pytest.importorskip("methods.registry")
    from bench.evaluation.run_spec import resolve_run
    from bench.run import RunOptions, run

    monkeypatch.setenv("DEXBENCH_HOME", str(tmp_path / "home"))
    spec = resolve_run("diffusion_policy", "door_open30", "smoke", max_episode_steps=8)
    rec = run(spec, RunOptions(seeds=1, data_root=str(data_root), ckpt_dir=str(tmp_path / "ckpt"),
                               out=str(tmp_path / "out"), log=lambda msg: None))
    assert rec["method"] == "diffusion_policy" and rec["task"] == "door_open30" and len(rec["episodes"]) == 1
    assert rec["eval_config"]["max_episode_steps"] == 8 and rec["problem"]["max_episode_steps"] == 8
    assert json.loads(open(rec["record_path"]).read())["summary"] == rec["summary"]
