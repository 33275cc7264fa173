"""The training gates as an instrument: known answers on synthetic cases (no simulator)."""
from __future__ import annotations

import json

import pytest
import torch

from bench.diagnostics import gates
from methods import registry
from tests import _dexhanddiff_toy as toy


def test_ema_window_reproduces_the_measured_lag_of_the_cpu_preset():
    # decay 0.995 every 10 steps from step 1000: the weight-averaged step is ~1740 at 3000 and ~2850 at 4500
    cfg = {"ema_decay": 0.995, "ema_update_every": 10, "ema_start_step": 1000}
    assert gates.ema_window(cfg, 3000)["mean_step"] == pytest.approx(1740, abs=15)
    assert gates.ema_window(cfg, 4500)["mean_step"] == pytest.approx(2850, abs=15)
    assert gates.ema_window(cfg, 3000)["window_steps"] == pytest.approx(2000)
    lean = {"ema_decay": 0.995, "ema_update_every": 5, "ema_start_step": 500}
    assert 60_000 - gates.ema_window(lean, 60_000)["mean_step"] == pytest.approx(995, abs=5)  # steady state


def test_rank_floor_is_zero_at_the_data_rank_and_positive_below():
    gen = torch.Generator().manual_seed(0)
    basis = torch.randn(3, 6, generator=gen)
    x = (torch.randn(400, 4, 3, generator=gen) @ basis) + 0.5
    assert float(gates.rank_floor(x[:200], x[200:], 3).max()) < 1e-10
    assert float(gates.rank_floor(x[:200], x[200:], 2).mean()) > 1e-2
    assert float(gates.rank_floor(x, x, 6).sum()) == 0.0


def test_loss_curve_tells_flat_from_falling(tmp_path):
    flat, falling = tmp_path / "flat.jsonl", tmp_path / "falling.jsonl"
    flat.write_text("".join(json.dumps({"step": s, "loss": 0.1, "diffusion_loss": 0.05 + 1e-7 * (1000 - s / 10)})
                            + "\n" for s in range(100, 10_001, 100)))
    falling.write_text("".join(json.dumps({"step": s, "loss": 1.0, "diffusion_loss": 1.0 / s ** 0.5}) + "\n"
                               for s in range(100, 10_001, 100)))
    cfg = gates.GateConfig()
    assert gates.loss_curve(gates.loss_rows(flat, 10_000), 10_000, cfg)["flat"] is True
    assert gates.loss_curve(gates.loss_rows(falling, 10_000), 10_000, cfg)["flat"] is False
    assert gates.loss_rows(tmp_path / "none.jsonl", 10_000) == []
    assert gates.loss_curve([], 10_000, cfg)["flat"] is None


@pytest.fixture(scope="module")
def toy_planner():
    torch.manual_seed(0)
    planner = registry.build_planner("dexhanddiff", toy.problem(), dim=8, dim_mults=(1, 2), horizon=8,
                                     n_diffusion_steps=8)
    train, held = toy.episodes(n=48, seed=0), toy.episodes(n=24, seed=1)
    planner.fit_normalizers(train)
    return planner, train, held


def _with_network(planner, fn):
    planner.diffusion.network = fn  # an instance attribute shadows the method


def test_the_gaussian_reference_beats_every_linear_denoiser(toy_planner):
    """The linear-Gaussian posterior mean is the best linear estimate of x0: two linear stand-ins for a network
    (the window mean, which ignores x_t, and x_t rescaled by 1/sqrt(abar)) must err more at every t >= 1 on
    held-out windows. And the pure-noise test must flag the one that ignores its input, not the other."""
    planner, train, held = toy_planner
    cfg = gates.GateConfig(windows=512, fit_windows=2000)
    fit = planner.diffusion_inputs(gates.sample_windows(planner, train, cfg.fit_windows, 1))
    test = planner.diffusion_inputs(gates.sample_windows(planner, held, cfg.windows, 0))
    mean = fit.x0.mean(0)
    ref = gates.GaussianReference(fit, planner.diffusion.alphas_cumprod)
    abar = planner.diffusion.alphas_cumprod
    try:
        _with_network(planner, lambda x, t, cond=None, cond_mask=None: mean.expand_as(x).clone())
        const = gates.denoising_errors(planner, test, ref)
        _with_network(planner, lambda x, t, cond=None, cond_mask=None: x / abar[t].sqrt().reshape(-1, 1, 1))
        rescaled = gates.denoising_errors(planner, test, ref)
    finally:
        del planner.diffusion.network
    for rows in (const["per_t"], rescaled["per_t"]):
        for r in rows[1:]:
            assert r["ref_state"] < r["state"], r
            assert r["ref_action"] < r["action"], r
    assert [r["ref_state"] for r in const["per_t"]] == sorted(r["ref_state"] for r in const["per_t"])
    q = const["input_tests"]["t_quarter"]
    assert const["input_tests"]["pure_noise_input"]["state"] == pytest.approx(const["per_t"][q]["state"])
    assert rescaled["input_tests"]["pure_noise_input"]["state"] > 1.5 * rescaled["per_t"][q]["state"]


def test_run_gates_fails_a_model_that_ignores_its_input(toy_planner, tmp_path):
    planner, train, held = toy_planner
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("".join(json.dumps({"step": s, "loss": 0.1}) + "\n" for s in range(10, 1001, 10)))
    fit = planner.diffusion_inputs(gates.sample_windows(planner, train, 2000, 1))
    mean = fit.x0.mean(0)
    try:
        _with_network(planner, lambda x, t, cond=None, cond_mask=None: mean.expand_as(x).clone())
        rec = gates.run_gates(planner, train, held, loss_log=gates.loss_rows(metrics, 1000), step=1000,
                              train_cfg={"ema_decay": 0.995, "ema_update_every": 5, "ema_start_step": 100},
                              cfg=gates.GateConfig(windows=256, fit_windows=2000))
    finally:
        del planner.diffusion.network
    v = rec["verdict"]
    assert not v["passes"]
    assert v["noise_ratio"] == pytest.approx(1.0)
    assert any("pure-noise" in f for f in v["failures"])
    assert any(f.startswith("t=") for f in v["failures"])
    assert rec["loss_curve"]["flat"] is True
    # coupling: a network that ignores x_t has no response to the goal quantity; the linear reference has one
    per_t = rec["coupling"]["per_t"]
    assert all(r["network"] == 0.0 for r in per_t) and all(r["reference"] > 0 for r in per_t[1:])
    assert rec["rank_floor"]["rank"] == 8 and rec["rank_floor"]["state"] >= 0.0
    json.dumps(rec)  # the record is JSON


def test_gates_are_stored_beside_the_model_and_reach_its_records(tmp_path, monkeypatch):
    """`bench.diagnostics.gates` on a trained smoke model: the record is kept beside the model, `bench.run`'s
    record carries the verdict, and an exported (shipped) model carries it in its provenance with the loss curve."""
    from bench import run as bench_run
    from bench import shipped
    from bench.evaluation.cell import prepare
    from data_collection import adroit
    from tests.bench.test_run import DAPG_DIR

    root = tmp_path / "data"
    adroit.build_dapg("door", episodes=4, seed=0, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=4,
                      progress=False)
    adroit.build_dapg("door", episodes=2, seed=1_000_000, root=root, dapg_dir=DAPG_DIR, workers=1, chunk_size=2,
                      progress=False, dataset_id="dexbench/door/dapg-heldout-v0")
    ckpt = tmp_path / "ckpt"
    prep = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=root, ckpt_dir=ckpt)
    rec = gates.gates_for("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=root, ckpt_dir=ckpt,
                          cfg=gates.GateConfig(windows=64, fit_windows=200))
    assert rec["verdict"]["passes"] is False and rec["heldout_data"]["episodes"] == 2
    stored = gates.stored_verdict(prep.run_dir, 20)
    assert stored is not None and stored["passes"] is False and len(stored["per_t"]) == 5
    out = tmp_path / "runs"
    assert bench_run.main(["--method", "dexhanddiff", "--task", "door_open30", "--preset", "smoke", "--data-source",
                           "dapg", "--data-root", str(root), "--ckpt-dir", str(ckpt), "--out", str(out)]) == 0
    (path,) = out.glob("*.json")
    assert json.loads(path.read_text())["gates"]["failures"] == stored["failures"]
    monkeypatch.setattr(shipped, "REPO", tmp_path / "repo")
    prov = json.loads((shipped.export(prep) / "provenance.json").read_text())
    assert prov["gates"]["passes"] is False and prov["loss_curve"][-1][0] == 20
