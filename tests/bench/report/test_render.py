"""bench.report.film (run as its former command, python -m bench.report.render): the observation -> qpos mapping of
the ghost, offscreen frames, and the film of a smoke episode (its ghost L2 equals bench.evaluation's for the same
seed), plus one-line user errors."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from bench.report import film
from bench.evaluation import episode_seed
from bench.tasks import get_task
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()
TASKS = ["door_open30", "pen_full", "hammer_full", "relocate_full", "block_full"]
W, H = 64, 48


def _run(args, home, timeout=300):
    env = {**os.environ, "DEXBENCH_HOME": str(home), "OMP_NUM_THREADS": "1", "DEXBENCH_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", "bench.report.render", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    from data_collection import adroit

    root = tmp_path_factory.mktemp("bench_render_data")
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    return root


@pytest.fixture
def offscreen_gl(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)  # restored afterwards
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    try:
        return film.select_gl()
    except film.UserError as e:
        pytest.skip(str(e))


def _flat(task, obs) -> np.ndarray:
    key = task.layout.obs_key
    return np.asarray(obs[key] if key is not None else obs, dtype=np.float64)


def _moved_env(task, steps=6):
    """An env a few random actions after reset; returns (env, qpos at reset, last step observation)."""
    env = task.make_env()
    obs, _ = env.reset(seed=episode_seed(0, 3))
    template = env.unwrapped.data.qpos.copy()
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(low, high).astype(np.float32))
    return env, template, _flat(task, obs)


def _consistent_obs(task, env) -> np.ndarray:
    """The observation of the current qpos (after mj_step, MuJoCo's positions lag qpos by one substep)."""
    u = env.unwrapped
    mujoco.mj_forward(u.model, u.data)
    return _flat(task, u._get_obs())


@pytest.mark.parametrize("task_id", TASKS)
def test_ghost_qpos_round_trip(task_id):
    task = get_task(task_id)
    env, template, step_obs = _moved_env(task)
    u = env.unwrapped
    try:
        obs, q_true = _consistent_obs(task, env), u.data.qpos.copy()
        gm = film.ghost_map(task)
        q = film.ghost_qpos(task, obs, template, u.model)
        for o, start, n in gm.copies:  # copied from the observation (block quaternion: already unit)
            np.testing.assert_allclose(q[start:start + n], obs[o:o + n], atol=1e-12)
        kept = sorted(set(range(u.model.nq)) - set(gm.set_qpos))
        np.testing.assert_array_equal(q[kept], template[kept])  # what the observation cannot set
        # obs -> qpos -> obs, by the env's own observation code
        u.data.qpos[:] = q
        mujoco.mj_forward(u.model, u.data)
        again = _flat(task, u._get_obs())
        np.testing.assert_allclose(again[list(gm.set_obs)], obs[list(gm.set_obs)], atol=1e-6)
        if task_id != "pen_full":  # the pen's roll about its axis is not observed; everything else is
            np.testing.assert_allclose(q[list(gm.set_qpos)], q_true[list(gm.set_qpos)], atol=1e-6)
            # the step observation (what planners see) lands within the one-substep lag of the true pose
            q_step = film.ghost_qpos(task, step_obs, template, u.model)
            assert np.abs(q_step - q_true)[list(gm.set_qpos)].max() < 0.02
    finally:
        env.close()


@pytest.mark.parametrize("task_id", TASKS)
def test_ghost_of_the_real_state_reproduces_the_real_frame(task_id, offscreen_gl):
    task = get_task(task_id)
    env, _, _ = _moved_env(task)
    panels = film.Panels(task, env, W, H)
    try:
        real = panels.real(env)
        ghost, q = panels.ghost(env, _consistent_obs(task, env))
        assert real.shape == (H, W, 3) and real.std() > 0, "a blank frame"
        np.testing.assert_array_equal(ghost, real)
        other, _ = panels.ghost(env, _consistent_obs(task, env) + 0.3)  # a different state looks different
        assert not np.array_equal(other, real)
    finally:
        panels.close()
        env.close()


def _plan_means(frames):
    by_plan: dict[int, list[float]] = {}
    for f in frames:
        if f["scored"]:
            by_plan.setdefault(f["plan"], []).append(f["ghost_l2"])
    return float(np.mean([np.mean(v) for v in by_plan.values()]))


def test_film_matches_evaluate(data_root, tmp_path, offscreen_gl):
    pytest.importorskip("methods.registry")
    from PIL import Image

    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    args = ["--method", "diffuser", "--task", "door_open30", "--preset", "smoke", "--data-root", str(data_root),
            "--ckpt-dir", str(ckpt), "--out", str(out), "--width", str(W), "--height", str(H), "--max-steps", "16"]
    p = _run(args, tmp_path / "home")
    assert p.returncode == 0, p.stderr
    stem = out / "door_open30_diffuser_smoke_try0_seed0"
    gif, strip, meta = stem.with_suffix(".gif"), Path(f"{stem}_strip.png"), stem.with_suffix(".json")
    assert gif.is_file() and strip.is_file() and meta.is_file()
    with Image.open(gif) as im:
        assert im.n_frames == 17 and im.size == (2 * W + 2, H + 3)  # frame 0 + one per step; real | ghost
    with Image.open(strip) as im:
        assert im.size[0] > 0
    m = json.loads(meta.read_text())
    assert (m["method"], m["task"], m["seed"], m["steps"]) == ("diffuser", "door_open30", episode_seed(0, 0), 16)
    assert m["command_line"].startswith("python -m bench.report.render --method diffuser")
    assert (ckpt / m["checkpoint"]["key"] / "TRAINED.json").is_file()
    assert [f["step"] for f in m["frames"]] == list(range(17)) and len(m["ghost_l2_per_frame"]) == 17
    assert m["ghost_l2_per_frame"] == [f["ghost_l2"] for f in m["frames"]]
    # the smoke model plans 8 states (its training horizon) and executes 8: state k=8 of a plan does not exist
    assert [f["ghost_l2"] is None for f in m["frames"]] == [k == 8 for k in (f["k"] for f in m["frames"])]

    # the same episode through bench.evaluation (same model, seed and generator seed)
    import torch

    from bench.evaluation.cell import prepare
    from bench.data import state_scale
    from bench.evaluation import evaluate, generator_seed, run_batch

    prep = prepare("diffuser", "door_open30", "smoke", data_root=data_root, ckpt_dir=ckpt, max_episode_steps=16)
    assert prep.train_info["trained"] is False and prep.model_key == m["checkpoint"]["key"]
    cfg = prep.eval_config(max_episode_steps=16, timing_episodes=0, progress=False)
    scale = state_scale(prep.data)
    rec = evaluate(prep.planner, prep.task, cfg, scale=scale, method_id="diffuser").records[0]
    assert rec["seed"] == m["seed"] and rec["generator_seed"] == m["generator_seed"]
    assert rec["ghost_l2"] == pytest.approx(m["ghost_l2_episode"], rel=1e-9)
    assert _plan_means(m["frames"]) == pytest.approx(rec["ghost_l2"], rel=1e-9)

    # per frame, recomputed here from the plans and states run_batch hands its hook
    seen = []

    def hook(*, step, k, envs, plan, states, done):
        seen.append((step, k, plan.states[0].double().numpy().copy(), states[0].astype(np.float64)))

    seeds = [episode_seed(0, i) for i in range(cfg.seeds)]
    gen = torch.Generator().manual_seed(generator_seed(0, cfg.seeds))
    prep.planner.eval()
    run_batch(prep.planner, prep.task, seeds, cfg, scale=scale, generator=gen, on_step=hook)
    expect = [None if k >= len(pred) else float(np.linalg.norm((pred[k] - s) / scale))
              for step, k, pred, s in seen if k > 0 or step == 0]
    got = m["ghost_l2_per_frame"]
    assert [x is None for x in got] == [x is None for x in expect]
    assert [x for x in got if x is not None] == pytest.approx([x for x in expect if x is not None], rel=1e-9)

    # only plan 1: its k = 0..8, the episode cut after it; the same numbers as in the full film
    p1 = _run(args + ["--plan-index", "1"], tmp_path / "home")
    assert p1.returncode == 0, p1.stderr
    m1 = json.loads(Path(f"{stem}_plan1.json").read_text())
    assert [(f["plan"], f["k"], f["step"]) for f in m1["frames"]] == [(1, k, 8 + k) for k in range(9)]
    with Image.open(f"{stem}_plan1.gif") as im:
        assert im.n_frames == 9
    full = {f["step"]: f["ghost_l2"] for f in m["frames"] if f["plan"] == 1}
    assert {f["step"]: f["ghost_l2"] for f in m1["frames"] if f["k"] > 0} == full


def _error(capsys, args) -> str:
    rc = film.main(args)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and "reward" not in line.lower()]
    assert rc == 2 and "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.mark.parametrize("args,expect", [
    (["--method", "nope", "--task", "door_open30"], "valid methods: diffuser"),
    (["--method", "diffuser", "--task", "nope"], "valid ids: door_open30"),
    (["--method", "diffuser", "--task", "door_open30", "--format", "avi"], "valid formats: gif, mp4"),
    (["--method", "diffuser", "--task", "door_open30", "--plan-index", "x"], "--plan-index must be"),
    (["--method", "diffuser", "--task", "door_open30", "--seed-index", "2"], "--seed-index must be in [0, 1]"),
    (["--method", "diffuser", "--task", "door_open30", "--plan-index", "3"], "3 plans (24 steps, replanning every 8)"),
    (["--method", "diffuser", "--task", "door_open30", "--fps", "0"], "--fps must be positive"),
    (["--method", "diffuser", "--task", "door_open30", "--camera", "nope"], "valid cameras: fixed, vil_camera"),
])
def test_user_errors_one_line(capsys, monkeypatch, args, expect):
    pytest.importorskip("methods.registry")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    assert expect in _error(capsys, args)


def test_mp4_without_an_encoder_suggests_gif(capsys, monkeypatch):
    monkeypatch.setattr(film, "ffmpeg_exe", lambda: None)
    assert "use --format gif" in _error(capsys, ["--method", "diffuser", "--task", "door_open30", "--format", "mp4"])


def test_actions_only_method_has_no_ghost(tmp_path, capsys):
    pytest.importorskip("methods.registry")
    line = _error(capsys, ["--method", "diffusion_policy", "--task", "door_open30",
                           "--ckpt-dir", str(tmp_path / "ckpt"), "--out", str(tmp_path / "out")])
    assert "predicts actions only" in line and not (tmp_path / "ckpt").exists()


def test_user_error_in_a_real_process_exits_2_without_traceback(tmp_path):
    p = _run(["--method", "diffuser", "--task", "door_open30", "--format", "webm"], tmp_path)
    lines = [line for line in p.stderr.splitlines() if line.strip() and "reward" not in line.lower()]
    assert p.returncode == 2 and "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    assert lines[0].startswith("error: unknown format 'webm'")


def test_gl_falls_back_to_osmesa_and_names_both_failures(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(film, "_use_backend_in_process", lambda backend: None)
    monkeypatch.setattr(film, "_probe_gl", lambda b: None if b == "osmesa" else "no EGL device")
    assert film.select_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(film, "_probe_gl", lambda b: f"no {b}")
    with pytest.raises(film.UserError, match="MUJOCO_GL=egl: no egl; MUJOCO_GL=osmesa: no osmesa"):
        film.select_gl()
