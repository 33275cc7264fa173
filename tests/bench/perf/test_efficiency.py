"""bench.perf.efficiency and the compiled-denoiser fast path (same plans as eager; checkpoints untouched)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from bench.perf.efficiency import build_timing_planner, control_frequency
from bench.presets import get_preset
from bench.tasks import get_task
from methods.accel import accelerate
from tests import REPO_ROOT

REPO = REPO_ROOT


def _plan(planner, task_obs_goal, sampler="ddpm", steps=5):
    obs, goal = task_obs_goal
    gen = torch.Generator().manual_seed(7)
    return planner.plan(obs, goal, history=obs[:, None], sampler=sampler, steps=steps, generator=gen, horizon=8)


@pytest.mark.slow
def test_compiled_denoiser_plans_like_eager_and_leaves_the_state_dict():
    task = get_task("door_open30")
    planner = build_timing_planner("dexhanddiff", task, get_preset("smoke"), "cpu")
    from bench.perf.profile_methods import reset_state

    o, g = reset_state(task)
    og = (torch.as_tensor(o[None], dtype=torch.float32), torch.as_tensor(g[None], dtype=torch.float32))
    keys = sorted(planner.state_dict())
    ref = _plan(planner, og)
    accelerate(planner, denoiser="inductor")
    fast = _plan(planner, og)
    assert sorted(planner.state_dict()) == keys, "the compiled module must not enter the checkpoint"
    # inductor's kernels reorder reductions by ISA: 20 guided denoising steps differ by up to 1.3e-4 on an AVX2
    # EPYC (under 1e-4 on an AVX-512 Xeon); the jit backend, the default, is bitwise (tests/methods/accel/test_denoiser.py)
    torch.testing.assert_close(fast.actions, ref.actions, atol=5e-4, rtol=1e-3)
    torch.testing.assert_close(fast.states, ref.states, atol=5e-4, rtol=1e-3)
    planner.train()  # training mode never uses the compiled path
    assert planner.diffusion._denoiser() is planner.diffusion.model
    accelerate(planner)
    planner.eval()
    torch.testing.assert_close(_plan(planner, og).actions, ref.actions)


def test_control_frequency_record():
    task = get_task("door_open90")
    planner = build_timing_planner("dexhanddiff", task, get_preset("smoke"), "cpu")
    rec = control_frequency(planner, task, sampler="dpmsolver++", steps=3, episode_steps=16, device="cpu")
    assert rec["env_steps"] == 16 and rec["plans"] == 2 and rec["control_hz"] > 0 and rec["plan_ms"] > 0
    assert rec["paper_hz"] == 5.04 and rec["ratio_vs_paper"] == pytest.approx(rec["control_hz"] / 5.04)


def test_control_repeats_interleave_and_keep_every_episode():
    from bench.perf.efficiency import format_table, measure_control

    seen = []
    recs = measure_control(["dexhanddiff"], ["door_open90"], [("dpmsolver++", 2), ("ddpm", 2)], episode_steps=8,
                           device="cpu", backends=("eager", "jit"), door_horizon=None, repeats=3, log=seen.append)
    assert [(r["sampler"], r["backend"]) for r in recs] == [
        ("dpmsolver++", "eager"), ("dpmsolver++", "jit"), ("ddpm", "eager"), ("ddpm", "jit")]
    for r in recs:
        assert r["repeats"] == 3 and len(r["control_hz_all"]) == 3 and len(r["plan_ms_all"]) == 3
        assert r["control_hz"] == sorted(r["control_hz_all"])[1]
        assert r["control_hz_min"] <= r["control_hz"] <= r["control_hz_max"]
        assert r["ratio_vs_paper"] == pytest.approx(r["control_hz"] / 5.04)
        assert r["env_steps"] == 8 and r["plans"] == 1 and r["horizon_setting"] == "protocol"
        assert (r["plan_horizon"], r["replan_every"]) == (32, 8)
    assert len(seen) == 4 and "episodes" in seen[0]
    assert "3: " in format_table(recs)


def test_paper_horizon_rows_only_where_the_paper_differs():
    """--horizons both: the door and the block also run at the paper's efficiency-section horizons (door executes
    32 per plan, block plans 8); the pen plans 32 / executes 8 in both, so it gets one row."""
    from bench.perf.efficiency import format_table, measure_control

    recs = measure_control(["dexhanddiff"], ["door_open90", "block_full", "pen_full"], [("dpmsolver++", 2)],
                           episode_steps=32, device="cpu", backends=("jit",), door_horizon=None, horizons="both",
                           log=lambda m: None)
    got = {(r["task"], r["horizon_setting"]): (r["plan_horizon"], r["replan_every"], r["plans"]) for r in recs}
    assert got == {("door_open90", "protocol"): (32, 8, 4), ("door_open90", "paper"): (32, 32, 1),
                   ("block_full", "protocol"): (32, 8, 4), ("block_full", "paper"): (8, 8, 4),
                   ("pen_full", "protocol"): (32, 8, 4)}
    assert "32/32*" in format_table(recs) and "paper's efficiency-section horizons" in format_table(recs)


@pytest.mark.parametrize("args,expect", [(["--variants", "magic:3"], "bad variant"),
                                         (["--tasks", "door_nope"], "unknown task"),
                                         (["--repeats", "0"], "--repeats must be >= 1")])
def test_efficiency_user_errors(args, expect):
    p = subprocess.run([sys.executable, "-m", "bench.perf.efficiency", *args], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert p.returncode == 2 and expect in p.stderr and "Traceback" not in p.stderr


def test_physics_share_times_the_simulator_and_puts_mj_step_back(monkeypatch):
    import os

    import mujoco

    from bench.perf.efficiency import measure_physics_share

    dapg = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))
    monkeypatch.setenv("HAND_DAPG_DIR", dapg)
    before = mujoco.mj_step
    rec = measure_physics_share(1, cores=2)
    assert mujoco.mj_step is before
    assert 0.0 < rec["mj_step_ms_per_step"] < rec["ms_per_step"] and 0.0 < rec["physics_share"] < 1.0
    assert rec["physics_floor_5000_s"] < rec["rollout_5000_s"]
    assert rec["rollout_5000_s"] == pytest.approx(5000 * 200 * rec["ms_per_step"] / 1e3 / 2)


def test_guide_cost_times_the_guided_and_unguided_plan_and_every_term():
    from bench.perf.guide_cost import measure_guide_cost

    (rec,) = measure_guide_cost(["door_open30"], steps=2, plan_reps=1, guide_reps=2, preset="smoke", log=lambda m: None)
    assert set(rec["term_step_ms"]) == {"align", "goal", "object_change", "dynamics"}
    assert all(v > 0 for v in rec["term_step_ms"].values())
    assert rec["guided_plan_ms"] > 0 and rec["unguided_plan_ms"] > 0 and rec["guide_share"] < 1
    assert rec["guide_steps_ms"] == pytest.approx(2 * rec["guide_step_ms"])
    assert rec["guide_backend"] == "graph" and rec["guide_step_ms_graph"] > 0


def test_timing_planner_takes_config_overrides():
    planner = build_timing_planner("dexhanddiff", get_task("door_open30"), get_preset("smoke"), "cpu", guide="none",
                                   dynamics_guide=False)
    assert planner.config.guide == "none" and planner.composed is None


def test_sweep_scaling_on_trained_models_never_trains_and_names_missing_ones(tmp_path):
    from bench.perf.efficiency import measure_sweep_scaling
    from bench.sweep.executors import LocalExecutor
    from bench.sweep.store import Store
    from bench.sweep import restrict, run_sweep
    from bench.tables import get_table
    from data_collection import adroit

    dapg_dir = os.environ.get("HAND_DAPG_DIR", str(REPO.parent / "shared" / "data" / "hand_dapg"))
    root = tmp_path / "data"
    adroit.build_dapg("door", episodes=2, seed=0, root=root, dapg_dir=dapg_dir, workers=1, chunk_size=2,
                      progress=False)
    kw = dict(tries=1, seeds=2, episode_steps=16, methods=["diffuser"], tasks=["door_open30", "door_open90"],
              train_models=False)
    with pytest.raises(ValueError, match="not trained in .*\\(diffuser\\)"):
        measure_sweep_scaling(root, 2, ckpt_dir=tmp_path / "empty", **kw)
    assert not (tmp_path / "empty").exists() or not any((tmp_path / "empty").iterdir()), "it started training"
    with pytest.raises(ValueError, match="no table1 cells"):
        measure_sweep_scaling(root, 2, ckpt_dir=tmp_path / "empty", **{**kw, "methods": ["nope"]})
    preset = get_preset("smoke").with_protocol(tries=1, seeds=2, max_episode_steps=16)
    run_sweep([restrict(get_table("table1"), {"diffuser"}, {"door_open30"})], preset, store=Store(tmp_path / "s"),
              executor=LocalExecutor(1), ckpt_dir=tmp_path / "ck", data_root=root, progress=False, log=lambda m: None)
    rec = measure_sweep_scaling(root, 2, ckpt_dir=tmp_path / "ck", **kw)
    assert rec["cells"] == 2 and rec["tasks"] == ["door_open30", "door_open90"] and rec["preset"] == "smoke"
    assert rec["wall_s_1_worker"] > 0 and rec["wall_s_2_workers"] > 0 and rec["speedup"] > 0


def test_training_comparison_is_printed_and_written(tmp_path, monkeypatch, capsys):
    """--train: the training records land in the JSON and their table (eager vs each option) is printed."""
    import json

    import bench.perf.train_speed as ts
    from bench.perf import efficiency

    real = ts.measure
    tiny = dict(methods=["diffuser"], steps=1, warmup=1, chunk=1, variants=["time_major"], data="synthetic",
                batch_size=8, planner_overrides=dict(dim=8, dim_mults=(1, 2), horizon=8, inv_dyn_hidden=32))
    monkeypatch.setattr(ts, "measure", lambda threads, device: real(threads=threads, device=device, **tiny))
    out = tmp_path / "eff.json"
    assert efficiency.main(["--skip-control", "--train", "--threads", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "time_major" in printed and "steps/s" in printed
    records = json.loads(out.read_text())["training"]
    assert {r["variant"] for r in records} >= {"eager", "time_major"}
