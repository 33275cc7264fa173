"""The training loop, checkpoints, EMA, windows dataset and dynamics models."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import nn

from methods.backbone import EMA, DiffusionConfig, GaussianDiffusion, Normalizer, TemporalUnet, make_loss_weights
from methods.checkpoint import (
    CheckpointConfigMismatch,
    CheckpointError,
    CheckpointMeta,
    checkpoint_key,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from methods.dynamics import DynamicsModel, InverseDynamics, transitions_from_episodes
from methods.training import BatchSampler, NonFiniteLossError, TrainConfig, WindowDataset, make_windows, train

H, D = 8, 4


@dataclass
class ToyConfig:
    horizon: int = H
    dim: int = 8
    dim_mults: tuple = (1, 2)
    action_weight: float = 10.0


def meta(**kw) -> CheckpointMeta:
    base = dict(method_id="toy", method_config=ToyConfig(), dataset_id="toy-lines-v0", dataset_hash="abc123",
                preset="smoke")
    base.update(kw)
    return CheckpointMeta(**base)


def toy_episodes(n: int = 12, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        t = rng.integers(10, 20)
        a, b = rng.uniform(-0.5, 0.5, D), rng.uniform(-0.05, 0.05, D)
        eps.append(a + b * np.arange(t)[:, None])
    return eps


def toy_module(seed: int = 0) -> GaussianDiffusion:
    torch.manual_seed(seed)
    cfg = ToyConfig()
    unet = TemporalUnet(D, dim=cfg.dim, dim_mults=cfg.dim_mults)
    return GaussianDiffusion(unet, DiffusionConfig(), make_loss_weights(H, D, action_dim=1, action_weight=10.0))


def small_train_config(**kw) -> TrainConfig:
    base = dict(steps=20, batch_size=16, lr=1e-3, ema_start_step=4, ema_update_every=2, log_every=5,
                checkpoint_every=10, progress=False, seed=3)
    base.update(kw)
    return TrainConfig(**base)


# ----------------------------------------------------------------------------------------------------------------
# Windows and sampling
# ----------------------------------------------------------------------------------------------------------------
def test_windows_pad_by_repeating_last_row():
    eps = [np.arange(5 * 2, dtype=np.float32).reshape(5, 2), np.ones((3, 2), np.float32) * 7]
    ds = WindowDataset(eps, horizon=4)
    assert len(ds) == 4 + 2  # starts 0..T-2 for each episode
    w = ds.materialize()
    assert w.shape == (6, 4, 2)
    np.testing.assert_array_equal(w[0].numpy(), eps[0][:4])
    np.testing.assert_array_equal(w[3].numpy(), np.stack([eps[0][3], eps[0][4], eps[0][4], eps[0][4]]))
    assert torch.equal(ds.episode, torch.tensor([0, 0, 0, 0, 1, 1]))
    assert torch.equal(ds.start, torch.tensor([0, 1, 2, 3, 0, 1]))
    nopad = make_windows(eps, horizon=4, pad=False)
    assert nopad.shape == (2, 4, 2)  # the 3-step episode gives none
    assert ds.rows().shape == (8, 2)
    goals = torch.tensor([[1.0], [2.0]])
    dds = WindowDataset(eps, horizon=4, episode_fields={"goal": goals})
    b = dds[torch.tensor([0, 5])]
    assert b["x"].shape == (2, 4, 2) and torch.equal(b["goal"], torch.tensor([[1.0], [2.0]]))


def test_batch_sampler_seeded():
    data = {"x": torch.arange(100.0)[:, None], "y": torch.arange(100)}
    a, b = BatchSampler(data, 8, seed=1), BatchSampler(data, 8, seed=1)
    for _ in range(3):
        ba, bb = a.sample(), b.sample()
        assert torch.equal(ba["x"], bb["x"]) and torch.equal(ba["x"][:, 0].long(), ba["y"])
    with pytest.raises(ValueError, match="rows"):
        BatchSampler({"x": torch.zeros(3), "y": torch.zeros(4)}, 2)


# ----------------------------------------------------------------------------------------------------------------
# Training loop
# ----------------------------------------------------------------------------------------------------------------
def test_training_loop_lowers_loss(tmp_path):
    module = toy_module()
    data = WindowDataset(toy_episodes(), H)
    g = torch.Generator().manual_seed(0)
    x = data.materialize()
    t = torch.randint(0, 20, (len(x),), generator=g)
    noise = torch.randn(x.shape, generator=g)

    def held_out_loss():  # fixed timesteps and noise: a deterministic measure
        with torch.no_grad():
            return module.compute_loss(x, timesteps=t, noise=noise)[0].item()

    before = held_out_loss()
    cfg = small_train_config(steps=200, batch_size=64, lr=3e-3, log_every=20, checkpoint_every=100)
    res = train(module, data, cfg, tmp_path / "run", meta())
    after = held_out_loss()
    assert after < 0.7 * before, (before, after)
    rows = [json.loads(line) for line in res.metrics_path.read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(20, 201, 20))
    assert rows[-1]["loss"] < rows[0]["loss"]
    assert {"diffusion_loss", "steps_per_s", "lr"} <= set(rows[0])
    assert res.step == 200 and latest_checkpoint(tmp_path / "run") == res.checkpoint
    assert res.checkpoint.name == "step_00000200"
    # TensorBoard event files beside metrics.jsonl (tensorboard is a pinned dependency)
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    # the EMA weights are a usable model too
    ema_model = res.ema.averaged_model()
    out = ema_model.sample(2, H, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.trajectory).all()


def _states(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_resume_is_bit_exact(tmp_path):
    data = WindowDataset(toy_episodes(), H)
    cfg = small_train_config(steps=20)
    full = toy_module()
    res_full = train(full, data, cfg, tmp_path / "full", meta())

    half = toy_module()
    train(half, data, small_train_config(steps=10), tmp_path / "split", meta())
    resumed = toy_module(seed=99)  # a fresh process would build (and randomly init) the module again
    torch.manual_seed(12345)  # and its global RNG would be elsewhere
    res = train(resumed, data, cfg, tmp_path / "split", meta())
    assert res.resumed_from == 10 and res.step == 20
    for k, v in _states(full).items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    for k, v in res_full.ema.state_dict().items():
        assert torch.equal(v, res.ema.state_dict()[k]), k
    a = load_checkpoint(res_full.checkpoint).training_state()
    b = load_checkpoint(res.checkpoint).training_state()
    assert torch.equal(a["rng"]["torch_cpu"], b["rng"]["torch_cpu"])
    # the metrics log has each step once
    steps = [json.loads(x)["step"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [5, 10, 15, 20]
    # resuming past the end is a no-op; a changed training config is refused
    assert train(toy_module(), data, cfg, tmp_path / "split", meta()).step == 20
    with pytest.raises(CheckpointError, match="train_config.lr"):
        train(toy_module(), data, small_train_config(steps=30, lr=5e-4), tmp_path / "split", meta())
    with pytest.raises(CheckpointConfigMismatch, match="dataset_hash"):
        train(toy_module(), data, small_train_config(steps=30), tmp_path / "split", meta(dataset_hash="zzz"))


class NaNAfter(nn.Module):
    """A regression model whose loss turns NaN at a given step."""

    def __init__(self, bad_step: int):
        super().__init__()
        self.lin = nn.Linear(D, 1)
        self.calls = 0
        self.bad_step = bad_step

    def loss(self, batch):
        self.calls += 1
        loss = (self.lin(batch[:, 0]) ** 2).mean()
        if self.calls >= self.bad_step:
            loss = loss * float("nan")
        return loss, {}


def test_nan_loss_stops_with_step_and_keeps_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = NaNAfter(bad_step=17)
    data = make_windows(toy_episodes(), H)
    cfg = small_train_config(steps=50, checkpoint_every=5)
    with pytest.raises(NonFiniteLossError, match="at step 17") as e:
        train(model, data, cfg, tmp_path / "run", meta())
    assert "step_00000015" in str(e.value) and e.value.step == 17
    ck = latest_checkpoint(tmp_path / "run")
    assert ck.name == "step_00000015"
    loaded = load_checkpoint(ck, meta())
    assert loaded.step == 15
    assert all(torch.isfinite(v).all() for v in loaded.tensors.values())
    # nothing was applied after the bad step: the live weights are still finite
    assert all(torch.isfinite(p).all() for p in model.parameters())


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------------------
def test_checkpoint_roundtrip_bit_exact(tmp_path):
    module = toy_module()
    norm = Normalizer.fit(np.concatenate(toy_episodes()), "limits")
    dyn = DynamicsModel(3, 1, hidden_dim=16)
    ema = EMA(module)
    opt = torch.optim.Adam(module.parameters())
    module.loss(torch.rand(4, H, D))[0].backward()
    opt.step()
    path = save_checkpoint(tmp_path / "ck", {"model": module, "ema": ema.state_dict(), "normalizer": norm,
                                             "dynamics": dyn}, meta(), step=7,
                           optimizer_state=opt.state_dict(), extra_config={"note": "hi"})
    loaded = load_checkpoint(path, meta())
    assert loaded.step == 7 and loaded.config["note"] == "hi" and loaded.key == meta().key()
    assert loaded.config["method_config"] == {"horizon": H, "dim": 8, "dim_mults": [1, 2], "action_weight": 10.0}
    assert {"torch", "diffusers", "safetensors"} <= set(loaded.config["versions"])
    fresh = toy_module(seed=5)
    loaded.load_into(fresh, "model")
    for k, v in module.state_dict().items():
        assert torch.equal(v, fresh.state_dict()[k]), k
    n2 = Normalizer.from_state_dict(loaded.group("normalizer"))
    assert torch.equal(n2.offset, norm.offset) and torch.equal(n2.scale, norm.scale) and n2.mode_name == "limits"
    d2 = DynamicsModel(3, 1, hidden_dim=16)
    loaded.load_into(d2, "dynamics")
    assert torch.equal(d2.net[1].running_var, dyn.net[1].running_var)
    opt2 = torch.optim.Adam(fresh.parameters())
    opt2.load_state_dict(loaded.optimizer_state())
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    with pytest.raises(KeyError, match="no tensor group"):
        loaded.group("inverse_dynamics")
    # overwriting in place is atomic and leaves no temp folders
    save_checkpoint(tmp_path / "ck", {"model": module}, meta(), step=8)
    assert load_checkpoint(tmp_path / "ck").step == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


def test_checkpoint_key_stable_and_sensitive():
    k = checkpoint_key("toy", ToyConfig(), "toy-lines-v0", "abc123", "smoke")
    assert k == meta().key() and len(k) == 16
    assert k == checkpoint_key("toy", {"action_weight": 10.0, "dim": 8, "dim_mults": [1, 2], "horizon": H},
                               "toy-lines-v0", "abc123", "smoke")  # dataclass == dict, tuple == list, any key order
    others = {
        checkpoint_key("toy2", ToyConfig(), "toy-lines-v0", "abc123", "smoke"),
        checkpoint_key("toy", ToyConfig(horizon=16), "toy-lines-v0", "abc123", "smoke"),
        checkpoint_key("toy", ToyConfig(), "toy-lines-v1", "abc123", "smoke"),
        checkpoint_key("toy", ToyConfig(), "toy-lines-v0", "abc124", "smoke"),
        checkpoint_key("toy", ToyConfig(), "toy-lines-v0", "abc123", "paper"),
    }
    assert k not in others and len(others) == 5


def test_checkpoint_config_mismatch_names_field(tmp_path):
    path = save_checkpoint(tmp_path / "ck", {"model": toy_module()}, meta())
    with pytest.raises(CheckpointConfigMismatch, match=r"method_config\.horizon") as e:
        load_checkpoint(path, meta(method_config=ToyConfig(horizon=16)))
    assert e.value.field == "method_config.horizon" and "16" in str(e.value)
    with pytest.raises(CheckpointConfigMismatch, match="method_id"):
        load_checkpoint(path, meta(method_id="other"))
    with pytest.raises(CheckpointConfigMismatch, match="preset"):
        load_checkpoint(path, meta(preset="paper"))
    load_checkpoint(path, meta())  # the right one loads


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_corrupt_checkpoint_names_file(tmp_path, damage):
    path = save_checkpoint(tmp_path / "ck", {"model": toy_module()}, meta())
    f = path / "model.safetensors"
    raw = bytearray(f.read_bytes())
    if damage == "truncate":
        f.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":
        raw[-10] ^= 0xFF
        f.write_bytes(raw)
    else:
        f.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_checkpoint(path, meta())
    # without the hash check safetensors' own error is wrapped, still naming the file
    if damage != "flip":
        with pytest.raises(CheckpointError, match="model.safetensors"):
            load_checkpoint(path, verify=False)
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        load_checkpoint(tmp_path / "missing")


# ----------------------------------------------------------------------------------------------------------------
# EMA
# ----------------------------------------------------------------------------------------------------------------
def test_ema_schedule():
    lin = nn.Linear(2, 1, bias=False)
    ema = EMA(lin, decay=0.5, update_every=2, start_step=4)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema.update(1)  # not an update step
    assert not torch.equal(ema.shadow["weight"], lin.weight)
    ema.update(2)  # warm-up: reset to the live weights
    assert torch.equal(ema.shadow["weight"], lin.weight)
    with torch.no_grad():
        lin.weight.fill_(3.0)
    ema.update(4)  # averaging: 0.5 * 1 + 0.5 * 3
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), 2.0))
    assert torch.allclose(ema.averaged_model().weight, torch.full((1, 2), 2.0))


# ----------------------------------------------------------------------------------------------------------------
# Dynamics models
# ----------------------------------------------------------------------------------------------------------------
def _linear_system(n_eps: int = 40, t: int = 25, s_dim: int = 5, a_dim: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    A = 0.9 * torch.eye(s_dim) + 0.05 * torch.randn(s_dim, s_dim, generator=g)  # stable
    B = 0.5 * torch.randn(a_dim, s_dim, generator=g)  # full rank: a is identifiable from (s, s')
    states, actions = [], []
    for _ in range(n_eps):
        s = [torch.randn(s_dim, generator=g) * 0.5]
        a = torch.randn(t, a_dim, generator=g) * 0.5
        for k in range(t):
            s.append(s[-1] @ A.T + a[k] @ B)
        states.append(torch.stack(s))
        actions.append(a)
    return transitions_from_episodes(states, actions)


def _fit(model: nn.Module, data: dict, steps: int = 300) -> list[float]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sampler = BatchSampler(data, 128, seed=0)
    losses = []
    for _ in range(steps):
        loss, _ = model.loss(sampler.sample())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_dynamics_model_learns_linear_dynamics():
    data = _linear_system()
    assert data["s"].shape == (40 * 25, 5) and data["a"].shape == (1000, 3)
    torch.manual_seed(0)
    model = DynamicsModel(5, 3, hidden_dim=64)
    losses = _fit(model, data)
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:10]), (losses[0], losses[-1])
    model.eval()
    s = torch.randn(2, 6, 5)  # a batch of trajectories works too
    a = torch.randn(2, 6, 3)
    assert model(s, a).shape == (2, 6, 5) and model.consistency_error(s, a).shape == (2,)
    full = DynamicsModel(67 - 28, 28)  # door: paper size (3 layers, hidden 512, BatchNorm)
    assert [m.out_features for m in full.net if isinstance(m, nn.Linear)] == [512, 512, 39]


def test_inverse_dynamics_learns():
    data = _linear_system(seed=1)
    torch.manual_seed(0)
    model = InverseDynamics(5, 3, hidden_dim=64)
    losses = _fit(model, data)
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:10]), (losses[0], losses[-1])
    assert model(torch.randn(7, 5), torch.randn(7, 5)).shape == (7, 3)


@pytest.mark.parametrize("cls,in_dims", [(DynamicsModel, (5, 3)), (InverseDynamics, (5, 5))])
@pytest.mark.parametrize("training", [True, False])
def test_in_place_relus_change_no_number(cls, in_dims, training):
    """The MLPs' ReLUs work in place (a speed choice): outputs and every gradient are bitwise those of the same
    network with out-of-place ReLUs, in training mode (BatchNorm batch statistics) and in eval mode (guidance)."""
    torch.manual_seed(0)
    model = cls(5, 3, hidden_dim=32).train(training)
    relus = [m for m in model.modules() if isinstance(m, nn.ReLU)]
    assert relus and all(r.inplace for r in relus)
    a, b = torch.randn(4, 6, in_dims[0]), torch.randn(4, 6, in_dims[1])
    results = []
    for inplace in (True, False):
        for r in relus:
            r.inplace = inplace
        model.zero_grad()
        xa, xb = a.clone().requires_grad_(), b.clone().requires_grad_()
        y = model(xa, xb)
        y.pow(2).sum().backward()
        results.append([y.detach(), xa.grad, xb.grad] + [p.grad.clone() for p in model.parameters()])
    assert all(torch.equal(u, v) for u, v in zip(*results))


def test_keep_steps_survive_pruning_and_are_resumable_changes(tmp_path):
    """A learning curve's checkpoints (keep_steps) are never pruned; adding them to a run in progress is allowed."""
    data = WindowDataset(toy_episodes(), H)
    train(toy_module(), data, small_train_config(steps=20, checkpoint_every=5, keep_checkpoints=1), tmp_path, meta())
    res = train(toy_module(), data, small_train_config(steps=40, checkpoint_every=5, keep_checkpoints=1,
                                                       keep_steps=(25, 35)), tmp_path, meta())
    assert res.resumed_from == 20
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*"))
    assert kept == ["step_00000025", "step_00000035", "step_00000040"]
    assert "keep_steps" in (tmp_path / "checkpoints" / "step_00000025" / "KEEP").read_text()
    with pytest.raises(ValueError, match="not multiples of checkpoint_every"):
        small_train_config(checkpoint_every=10, keep_steps=(15,))
