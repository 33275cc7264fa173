"""data_collection.block.learner: the compact, committable learner checkpoint (safetensors + JSON, no replay buffer)."""
from __future__ import annotations

import json
import random
import re

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")
pytest.importorskip("safetensors")

import torch  # noqa: E402

from data_collection.block import env as benv  # noqa: E402
from data_collection.block import learner as bl  # noqa: E402
from data_collection.block.config import get_config  # noqa: E402
from data_collection.block.train import TrainError, _identity, base_vec_env, train  # noqa: E402

KW = dict(eval_every=300, eval_episodes=2, checkpoint_every=300, log_every=300, progress=False)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _equal(a, b, where="") -> None:
    """Deep equality of nested dicts/lists/tuples/arrays/tensors, types of containers included."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a.cpu(), b.cpu()), where
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, where
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, set(a) ^ set(b))
        for k in a:
            _equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


def _global_rng():
    return random.getstate(), np.random.get_state(), torch.get_rng_state()


def _set_global_rng(s) -> None:
    random.setstate(s[0])
    np.random.set_state(s[1])
    torch.set_rng_state(s[2])


def _trained(cfg, steps: int):
    model = bl.build_model(cfg, seed=0)
    model.learn(total_timesteps=steps, progress_bar=False)
    return model


@pytest.mark.parametrize("norm", [False, True], ids=["raw", "obs-normalised"])
def test_export_load_reproduces_the_learner_exactly(tmp_path, norm):
    # 2 envs, 300 steps: 25 updates (Adam state filled), both envs 50 steps into their second episode
    cfg = get_config("tiny").with_changes(n_envs=2, learning_starts=250, normalize_obs=norm)
    a = _trained(cfg, 300)
    history = {"wall_s": 12.5, "evals": [{"steps": 300, "success": 0.5}], "curve": [{"steps": 300}], "best": None}
    ident = _identity(cfg, 0, 2)
    meta_file = bl.export_learner(a, history, ident, tmp_path / "L")
    rng_ref = _global_rng()
    assert a._n_updates == 25 and len(a.actor.optimizer.state) > 0
    assert [benv.full_env_state(e)["elapsed_steps"] for e in base_vec_env(a.get_env()).envs] == [50, 50]
    raw = meta_file.read_text()
    assert "pickle" not in raw and json.loads(raw)["format"] == bl.FORMAT

    b, hist_b, meta = bl.load_learner(tmp_path / "L", cfg, identity=ident)
    assert hist_b == history and meta["identity"] == ident and meta["steps"] == 300
    _equal(_global_rng(), rng_ref, "global rng")
    assert a.action_space.np_random.bit_generator.state == b.action_space.np_random.bit_generator.state
    for k in ("num_timesteps", "_n_updates", "_episode_num", "_current_progress_remaining"):
        assert getattr(a, k) == getattr(b, k), k
    _equal(a.policy.state_dict(), b.policy.state_dict(), "policy")
    assert set(a.policy.state_dict()) >= {"actor.mu.weight", "critic.qf0.0.weight", "critic_target.qf1.0.weight"}
    for name in ("actor", "critic"):
        _equal(getattr(a, name).optimizer.state_dict(), getattr(b, name).optimizer.state_dict(), name)
    _equal(a.ent_coef_optimizer.state_dict(), b.ent_coef_optimizer.state_dict(), "ent_coef optimiser")
    assert torch.equal(a.log_ent_coef, b.log_ent_coef) and b.log_ent_coef.requires_grad
    assert b.ent_coef_optimizer.param_groups[0]["params"][0] is b.log_ent_coef, "the optimiser still steps it"
    for ea, eb in zip(base_vec_env(a.get_env()).envs, base_vec_env(b.get_env()).envs):
        _equal(benv.full_env_state(ea), benv.full_env_state(eb), "env")
    _equal(a._last_obs, b._last_obs, "last_obs")
    _equal(a._last_episode_starts, b._last_episode_starts, "episode starts")
    assert list(a.ep_info_buffer) == list(b.ep_info_buffer) and list(a.ep_success_buffer) == list(b.ep_success_buffer)
    if norm:
        ra, rb = a.get_vec_normalize_env().obs_rms, b.get_vec_normalize_env().obs_rms
        assert all(np.array_equal(ra[k].mean, rb[k].mean) and np.array_equal(ra[k].var, rb[k].var)
                   and ra[k].count == rb[k].count for k in ra)
        _equal(a._last_original_obs, b._last_original_obs, "last original obs")
    assert b.replay_buffer.size() == 0, "no replay buffer in this format"

    # and they act the same: 60 more policy steps per env (no update) from the same global RNG state, across an
    # episode end (the env's own RNG, not the vec env's seed, draws the next goal)
    for m in (a, b):
        _set_global_rng(rng_ref)
        bl.warm_up(m, 120)
    _equal(a._last_obs, b._last_obs, "after 60 more steps per env")
    assert b.replay_buffer.size() == 60 and b._episode_num == a._episode_num == 4
    for k in ("observation", "desired_goal"):
        assert np.array_equal(a.replay_buffer.observations[k][150:210], b.replay_buffer.observations[k][:60]), k
    assert np.array_equal(a.replay_buffer.actions[150:210], b.replay_buffer.actions[:60])


def test_corrupt_truncated_or_mismatching_weights_name_the_file(tmp_path):
    cfg = get_config("tiny")
    model = _trained(cfg, 200)
    good = tmp_path / "L"
    bl.export_learner(model, {"wall_s": 0.0, "evals": [], "curve": [], "best": None}, _identity(cfg, 0, 2), good)
    weights = good / "learner.safetensors"
    blob = weights.read_bytes()

    flipped = bytearray(blob)
    flipped[len(blob) // 2] ^= 0xFF
    weights.write_bytes(bytes(flipped))
    with pytest.raises(bl.LearnerError, match=r"learner\.safetensors: sha256 .* does not match .*learner\.json"):
        bl.read_learner(good)
    weights.write_bytes(blob[: len(blob) // 3])
    with pytest.raises(bl.LearnerError, match=r"learner\.safetensors: sha256 .*corrupt, truncated"):
        bl.read_learner(good)
    weights.write_bytes(blob)
    bl.read_learner(good)  # intact again
    meta = json.loads((good / "learner.json").read_text())
    (good / "learner.json").write_text(json.dumps({**meta, "weights_sha256": "0" * 64}))
    with pytest.raises(bl.LearnerError, match=re.escape(str(weights)) + ": sha256"):
        bl.read_learner(good)
    (good / "learner.json").unlink()
    with pytest.raises(bl.LearnerError, match=r"learner\.json is missing: an incomplete export"):
        bl.read_learner(good)
    with pytest.raises(bl.LearnerError, match="no learner checkpoint there"):
        bl.read_learner(tmp_path / "nowhere")


def test_identity_mismatch_lists_what_differs(tmp_path):
    cfg = get_config("tiny")
    train(cfg, 300, tmp_path / "a", save_learner=tmp_path / "L", **KW)
    with pytest.raises(TrainError, match=r"other settings than this run: hyperparameters\.batch_size: learner 32, "
                                         r"this run 64; hyperparameters\.net_arch: learner \[32, 32\], "
                                         r"this run \[16\]"):
        train(cfg.with_changes(batch_size=64, net_arch=(16,)), 900, tmp_path / "b", learner=tmp_path / "L", **KW)
    with pytest.raises(TrainError, match="seed: learner 0, this run 1"):
        train(cfg, 900, tmp_path / "c", learner=tmp_path / "L", seed=1, **KW)
    assert not (tmp_path / "b" / "run.json").exists(), "a refused learner leaves no run folder behind"
    with pytest.raises(TrainError, match="at least 100"):
        train(cfg, 900, tmp_path / "d", learner=tmp_path / "L", warmup_steps=50, **KW)


def test_resume_from_learner_warms_up_then_trains_and_continues_the_history(tmp_path):
    from data_collection.block.__main__ import main

    cfg = get_config("tiny")
    first = train(cfg, 300, tmp_path / "a", save_learner=tmp_path / "L", **KW)
    n_updates = first["model"]._n_updates
    meta = json.loads((tmp_path / "L" / "learner.json").read_text())
    assert meta["steps"] == 300 and [e["steps"] for e in meta["history"]["evals"]] == [300]
    # the CLI's export of the same run's checkpoint is the same learner, byte for byte
    assert main(["export-learner", "--run-dir", str(tmp_path / "a"), "--out", str(tmp_path / "L2")]) == 0
    meta2 = json.loads((tmp_path / "L2" / "learner.json").read_text())
    assert meta2["weights_sha256"] == meta["weights_sha256"] and meta2["state"] == meta["state"]

    # warm-up alone: 200 policy steps into the empty buffer, no update, weights untouched
    model, _, _ = bl.load_learner(tmp_path / "L", cfg)
    w0 = {k: v.clone() for k, v in model.policy.state_dict().items()}
    bl.warm_up(model, 200)
    assert model.num_timesteps == 500 and model._n_updates == n_updates and model.replay_buffer.size() == 200
    assert all(torch.equal(w0[k], v) for k, v in model.policy.state_dict().items())
    model.get_env().close()

    out = train(cfg, 900, tmp_path / "b", learner=tmp_path / "L", warmup_steps=100, save_learner=tmp_path / "L", **KW)
    m = out["model"]
    assert out["steps"] == 900 and m._n_updates == n_updates + (900 - 400), "one update per step after the warm-up"
    assert [e["steps"] for e in out["evals"]] == [300, 600, 900], "the evaluations continue the learner's"
    curve = [json.loads(line) for line in (tmp_path / "b" / "curve.jsonl").read_text().splitlines()]
    assert [c["steps"] for c in curve] == [300, 400, 600, 900] and curve[1]["warmup_steps"] == 100
    assert curve[-1]["wall_s"] > curve[0]["wall_s"]
    meta = json.loads((tmp_path / "L" / "learner.json").read_text())
    h = meta["history"]
    assert meta["steps"] == 900 and h["warmup_steps"] == 100 and h["warmups"][0]["steps_before"] == 300
    assert (tmp_path / "b" / "ckpt_000000900").is_dir()
    again = train(cfg, 900, tmp_path / "b", learner=tmp_path / "L", **KW)  # own checkpoint first; learner unread
    assert again["steps"] == 900 and again["model"]._n_updates == m._n_updates


def test_export_sizes_tiny_and_fast(tmp_path):
    cfg = get_config("tiny")
    bl.export_learner(_trained(cfg, 200), {"wall_s": 0.0, "evals": [], "curve": [], "best": None},
                      _identity(cfg, 0, 2), tmp_path / "tiny")
    assert bl.export_bytes(tmp_path / "tiny") < 300_000

    # `fast`'s learner, untrained but at its full size: Adam moments allocated (one zero-gradient step changes no
    # weight) and a history and Monitor episode lists as long as a 3M-step run's (15000 episodes per env)
    fast = get_config("fast").with_changes(buffer_size=10_000)  # the buffer is not exported
    model = bl.build_model(fast, seed=0)
    model._last_obs = model.env.reset()
    for opt in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.zeros_like(p)
        opt.step()
    for e in base_vec_env(model.get_env()).envs:
        mon = e
        while type(mon).__name__ != "Monitor":
            mon = mon.env
        mon.episode_returns, mon.episode_lengths = [-87.0] * 15000, [100] * 15000
        mon.episode_times = [12345.678901 + i for i in range(15000)]
    history = {"wall_s": 86400.0, "best": {"success": 0.61, "steps": 650_000},
               "curve": [{"steps": s, "wall_s": s / 30.0, "episodes": s // 100, "train_success_last100": 0.47,
                          "env_steps_per_s": 31.25} for s in range(2000, 3_000_001, 2000)],
               "evals": [{"steps": s, "success": 0.55, "n_episodes": 100, "n_success": 55, "seeds": [0, 99],
                          "rule_vs_info_flag_mismatches": 0, "wall_s": s / 30.0, "eval_s": 40.1}
                         for s in range(25_000, 3_000_001, 25_000)]}
    bl.export_learner(model, history, _identity(fast, 0, 100), tmp_path / "fast")
    size = bl.export_bytes(tmp_path / "fast")
    weights = (tmp_path / "fast" / "learner.safetensors").stat().st_size
    print(f"fast learner export: {size / 2**20:.2f} MiB ({weights / 2**20:.2f} MiB weights)")
    assert weights > 6 * 2**20, "the moments are there (~7 MB of float32)"
    assert size <= bl.MAX_BYTES == 12 * 2**20
    model.get_env().close()


def test_cli_learner_options(tmp_path, monkeypatch, capsys):
    from data_collection.block.__main__ import main

    base = ["train", "--config", "tiny", "--run-dir", str(tmp_path / "run"), "--quiet"]
    assert main(base + ["--learner", str(tmp_path), "--no-learner"]) == 2
    assert main(base + ["--learner", str(tmp_path / "none")]) == 2
    assert "learner.json is missing: no learner checkpoint there" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    monkeypatch.setattr(bl, "DEFAULT_DIR", tmp_path / "none")
    assert bl.default_learner() is None, "no committed learner: train starts fresh"
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "learner.safetensors").write_bytes(b"x")
    assert bl.default_learner() == tmp_path / "none", "an incomplete one is read (and refused loudly)"
    assert main(["export-learner", "--run-dir", str(tmp_path / "nope"), "--out", str(tmp_path / "L")]) == 2
    assert "run.json is missing" in capsys.readouterr().err
