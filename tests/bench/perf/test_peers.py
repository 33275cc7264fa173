"""bench.perf.peers: the diffusers pipeline adapter, the tiny end-to-end measurement, lerobot absent. No speed asserted."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("diffusers")
torch = pytest.importorskip("torch")

from bench.perf import peers  # noqa: E402

TINY_CHANNELS = (32, 64)  # the value function's mid block needs >= 32 at its last level (GroupNorm of 8 groups)


def _tiny_pipeline(S=5, A=3, steps=3):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(50, S)).astype(np.float32)
    act = rng.uniform(-1, 1, (50, A)).astype(np.float32)
    return peers.build_diffusers_pipeline(obs, act, steps=steps, channels=TINY_CHANNELS), obs[0]


@pytest.mark.parametrize("batch,n_guide", [(1, 2), (3, 2), (1, 0)])
def test_value_guided_adapter_plans(batch, n_guide):
    torch.set_num_threads(1)
    pipe, obs = _tiny_pipeline()
    plan = pipe(obs.astype(np.float64), batch_size=batch, planning_horizon=8, n_guide_steps=n_guide,
                return_plan=True)
    assert plan.shape == (batch, 8, 3)
    assert np.isfinite(plan).all()
    first = pipe(obs.astype(np.float64), batch_size=batch, planning_horizon=8, n_guide_steps=n_guide)
    assert first.shape == (3,)


def test_stock_pipeline_fails_at_batch_one():
    """Why the adapter exists: the stock __call__ drops the batch axis at batch 1 (documented in bench.perf.peers)."""
    from diffusers.experimental import ValueGuidedRLPipeline

    torch.set_num_threads(1)
    pipe, obs = _tiny_pipeline()
    with pytest.raises(IndexError):
        ValueGuidedRLPipeline.__call__(pipe, obs.astype(np.float64), batch_size=1, planning_horizon=8)


def test_measure_peers_tiny_and_lerobot_absent(tmp_path):
    comps: list[dict] = []
    records = peers.measure_peers(
        horizon=8, transition_dim=67, steps=3, batch=1, repeats=2, threads=1, warmup=1,
        ours_model={"dim": 8, "dim_mults": (1, 2), "horizon": 8}, diffusers_channels=TINY_CHANNELS,
        lerobot_venv=tmp_path / "no-such-venv", episodes=2, episode_len=20, comparisons=comps)
    by_id = {r["id"]: r for r in records}
    ours_ids = ("ours/dexhanddiff", "ours/dexhanddiff_unguided", "ours/noguide", "ours/dexhanddiff[eager]",
                "ours/dexhanddiff_unguided[eager]", "ours/dexhanddiff[gemm]", "ours/dexhanddiff_unguided[gemm]")
    for rid in ours_ids + ("diffusers/ValueGuidedRLPipeline", "diffusers/ValueGuidedRLPipeline_unguided"):
        r = by_id[rid]
        assert r["status"] == "ok"
        assert r["plan_ms_median"] > 0 and r["plan_ms_iqr"] >= 0
        assert r["horizon"] == 8 and r["steps"] == 3 and r["batch"] == 1 and r["threads"] == 1
        assert r["params"]["total"] > 0 and r["versions"]["torch"]
        assert r["actions_shape"] == [1, 8, 28]
        for key in ("peer", "model", "transition_dim", "device", "notes"):
            assert key in r
    assert by_id["ours/dexhanddiff"]["transition_dim"] == 67
    assert by_id["ours/dexhanddiff"]["config"]["denoiser_backend"] == "jit"
    assert by_id["ours/dexhanddiff[eager]"]["config"]["denoiser_backend"] == "eager"
    assert by_id["ours/dexhanddiff_unguided[gemm]"]["config"]["denoiser_backend"] == "gemm"
    assert by_id["diffusers/ValueGuidedRLPipeline"]["transition_dim"] == 67
    for rid in ("diffusers/ValueGuidedRLPipeline", "diffusers/ValueGuidedRLPipeline_unguided"):
        r = by_id[rid]
        assert r["ratio_ours_over_peer"] > 0
        assert isinstance(r["meets_target"], bool)
        assert set(r["ratios"]) == {f"{rid}/this" for rid in ours_ids}
    assert by_id["diffusers/ValueGuidedRLPipeline"]["ratio_ours_id"] == "ours/dexhanddiff"
    assert by_id["diffusers/ValueGuidedRLPipeline_unguided"]["ratio_ours_id"] == "ours/dexhanddiff_unguided"
    le = by_id["lerobot/DiffusionPolicy"]
    assert le["peer"] == "lerobot" and le["status"] == "not installed" and "torch" in le["why"]
    assert le["plan_ms_median"] is None and le["ratio_ours_over_peer"] is None
    pairs = {(c["ours"], c["peer"]) for c in comps}
    assert ("ours/dexhanddiff", "diffusers/ValueGuidedRLPipeline") in pairs
    assert ("ours/dexhanddiff_unguided[gemm]", "diffusers/ValueGuidedRLPipeline_unguided") in pairs
    assert all(c["ratio"] > 0 for c in comps if c["peer"].startswith("diffusers/"))
    table = peers.format_table(records)
    assert "not installed" in table and "diffusers/ValueGuidedRLPipeline" in table
    json.dumps(records, allow_nan=False)  # the CLI writes them as JSON


def test_transition_dim_is_checked():
    with pytest.raises(ValueError, match="67"):
        peers.measure_peers(transition_dim=10, lerobot_venv=None)


@pytest.mark.skipif(not (peers.DEFAULT_LEROBOT_VENV / "bin" / "python").exists(),
                    reason="no lerobot venv (scripts/lerobot_venv.sh)")
def test_lerobot_child_tiny():
    """Only where the separate lerobot venv exists: the timing child runs a tiny DiffusionPolicy."""
    S, G, A = 5, 1, 3

    def st(n):
        return {"min": [-1.0] * n, "max": [1.0] * n, "mean": [0.0] * n, "std": [1.0] * n}

    rows = peers.lerobot_row(peers.DEFAULT_LEROBOT_VENV, obs=[0.1] * S, goal=[0.5] * G,
                             stats={"observation.state": st(S), "observation.environment_state": st(G),
                                    "action": st(A)},
                             horizon=8, steps=3, batch=1, repeats=1, warmup=0, threads=1, device="cpu", seed=0,
                             down_dims={"tiny": (16, 32)}, timeout_s=300)
    assert len(rows) == 1 and rows[0]["status"] == "ok", rows[0].get("why")
    assert rows[0]["plan_ms_median"] > 0 and rows[0]["actions_shape"] == [1, 8, A]
    assert rows[0]["versions"]["lerobot"]
