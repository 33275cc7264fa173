"""Speed options of the training loop (methods.accel.train.SpeedOptions, handed to the plain loop as its step
object): same losses and weights as the plain eager loop, resume with them, option validation, checkpoint keys
untouched, and the checkpoints record them as before. Speed itself is measured by bench.perf.train_speed, not here."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torch import nn

from bench.presets import PRESETS
from bench.perf.train_speed import check_variants, normalised_away
from methods.accel import train as fast_train
from methods.checkpoint import CheckpointMeta, latest_checkpoint, load_checkpoint
from methods.dexhanddiff import DexHandDiff, DexHandDiffConfig
from methods.training import (
    RESUMABLE_CHANGES,
    BatchSampler,
    NonFiniteLossError,
    TrainConfig,
    make_windows,
    train,
)
from tests import _dexhanddiff_toy as toy

# the paper's model shape, shrunk: joint S&A U-Net, BatchNorm dynamics model, consistency loss, inpainting
TINY = dict(horizon=8, dim=8, dim_mults=(1, 2), dynamics_hidden=32)
FAST = dict(adam_impl="fused", compile=True, compile_backend="aot_eager", sync_every=4)
ORIGINAL_TRAIN_FIELDS = ("steps", "batch_size", "lr", "grad_clip_norm", "ema_decay", "ema_update_every",
                         "ema_start_step", "log_every", "checkpoint_every", "keep_checkpoints", "keep_steps", "seed",
                         "progress")


@pytest.fixture(scope="module")
def toy_data():
    return toy.problem(), toy.episodes(8, T=20)


def _config(steps=20, **kw) -> TrainConfig:
    base = dict(steps=steps, batch_size=16, lr=1e-3, ema_start_step=6, ema_update_every=2, log_every=1,
                checkpoint_every=10, progress=False, seed=5)
    base.update(kw)
    return TrainConfig(**base)


def _speed(**options) -> fast_train.SpeedOptions:
    return fast_train.SpeedOptions(**options)


def _run(toy_data, run_dir, steps=20, seed=0, **options):
    """Train a fresh tiny DexHandDiff; returns (per-step losses, initial weights, final module, result)."""
    problem, data = toy_data
    torch.manual_seed(seed)
    cfg = DexHandDiffConfig(**TINY)
    planner = DexHandDiff(cfg, problem)
    planner.fit_normalizers(data)
    init = {k: v.clone() for k, v in planner.state_dict().items()}
    meta = CheckpointMeta("dexhanddiff", cfg, data.dataset_id, data.dataset_hash, "test")
    losses = []
    res = train(planner, planner.training_data(data), _config(steps), run_dir, meta,
                on_log=lambda step, logs: losses.append(logs["loss"]), speed=_speed(**options))
    return losses, init, planner, res


def _weight_rel_diff(a: nn.Module, b: nn.Module, init: dict) -> float:
    """||w_a - w_b|| / ||w_b - w_init|| over the parameters that matter: 0 for bit-identical training. Biases
    right before a GroupNorm/BatchNorm are left out (``bench.perf.train_speed.normalised_away``): the normalisation cancels
    them, so their gradient is round-off that Adam turns into +-lr steps, a random walk any other rounding changes."""
    skip = normalised_away(a)
    assert skip  # the tiny DexHandDiff has both kinds
    names = [n for n, _ in a.named_parameters() if n not in skip]
    wa = torch.cat([a.state_dict()[n].reshape(-1) for n in names])
    wb = torch.cat([b.state_dict()[n].reshape(-1) for n in names])
    w0 = torch.cat([init[n].reshape(-1) for n in names])
    return float((wa - wb).norm() / (wb - w0).norm())


@pytest.fixture(scope="module")
def reference(toy_data, tmp_path_factory):
    return _run(toy_data, tmp_path_factory.mktemp("ref"))


# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [
    {"adam_impl": "foreach"},
    {"sync_every": 3},
    {"compile": True, "compile_backend": "aot_eager"},
], ids=["foreach", "sync_every", "compile_aot_eager"])
def test_bit_identical_options(toy_data, reference, tmp_path, options):
    """On the CPU these run the very same kernels as the plain loop: identical losses and weights."""
    ref_losses, _, ref_model, ref_res = reference
    losses, _, model, res = _run(toy_data, tmp_path, **options)
    assert losses == ref_losses
    for k, v in ref_model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    for k, v in ref_res.ema.state_dict().items():
        assert torch.equal(v, res.ema.state_dict()[k]), k


def test_fast_path_matches_reference(toy_data, reference, tmp_path):
    """Fused Adam + compiled loss + deferred NaN check: same losses to float tolerance over 20 steps, same
    weights within tolerance (relative to how far training moved them)."""
    ref_losses, init, ref_model, _ = reference
    losses, init2, model, _ = _run(toy_data, tmp_path, **FAST)
    assert all(torch.equal(init[k], init2[k]) for k in init)
    assert len(losses) == len(ref_losses) == 20
    assert losses[0] == pytest.approx(ref_losses[0], rel=1e-6)  # fused Adam only acts after the first loss
    # round-off that Adam's normalised steps amplify: up to 1.3e-4 relative by step 20 on an AVX2 EPYC
    assert losses == pytest.approx(ref_losses, rel=5e-4)
    assert _weight_rel_diff(model, ref_model, init) < 5e-3  # 2.6e-3 on an AVX2 EPYC, under 1e-3 on an AVX-512 Xeon
    # and the trained models compute the same function (deterministic loss: fixed timesteps and noise)
    problem, data = toy_data
    batch = BatchSampler(ref_model.training_data(data), 64, seed=1).sample()
    x = torch.cat([batch["a"], batch["s"]], dim=-1)
    t = torch.randint(0, 20, (64,), generator=torch.Generator().manual_seed(0))
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        la = ref_model.diffusion.compute_loss(x, timesteps=t, noise=noise)[0]
        lb = model.diffusion.compute_loss(x, timesteps=t, noise=noise)[0]
    assert float(lb) == pytest.approx(float(la), rel=5e-4)  # 1.0e-4 on an AVX2 EPYC


def test_time_major_layout_matches_reference(toy_data, reference, tmp_path, monkeypatch):
    """``unet_layout="time_major"`` (every convolution as per-position products, the one-exponential Mish): the
    same training to float tolerance, and the checkpoint's U-Net is back in its channels-first layout."""
    from methods.accel import time_major

    monkeypatch.setattr(time_major, "MAX_PRODUCT_LENGTH", 10**6)
    monkeypatch.setattr(time_major, "MIN_PRODUCT_WEIGHT", 0)
    calls = []
    monkeypatch.setattr(time_major, "forward", lambda *a, _f=time_major.forward: calls.append(1) or _f(*a))
    ref_losses, init, ref_model, _ = reference
    losses, _, model, _ = _run(toy_data, tmp_path, unet_layout="time_major")
    assert len(calls) == 20  # the time-major path ran, once a step
    assert losses[0] == pytest.approx(ref_losses[0], rel=1e-5)
    # Adam-amplified round-off: up to 2.4e-4 relative (losses) and 1.9e-3 (weights) by step 20 on an AVX2 EPYC;
    # a wrong gradient anywhere would be off by order one
    assert losses == pytest.approx(ref_losses, rel=1e-3)
    assert _weight_rel_diff(model, ref_model, init) < 1e-2
    assert all(m.layout == "channels_first" for m in model.modules() if hasattr(m, "layout"))


def test_inductor_draws_the_same_noise(tmp_path):
    """With the inductor backend the loss's random ops are the eager kernels (fallback_random): same timesteps and
    noise from the same global RNG, so the compiled loss equals the eager one to float round-off."""

    class Noisy(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(4, 4)

        def loss(self, batch):
            t = torch.randint(0, 10, (batch.shape[0], 1)).float()
            noise = torch.randn_like(batch)
            loss = ((self.lin(batch + noise * t / 10) - batch) ** 2).mean()
            return loss, {"t_mean": t.mean()}

    data = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
    meta = CheckpointMeta("noisy", {}, "d", "h")
    out = {}
    for name, opts in (("eager", {}), ("inductor", {"compile": True})):
        torch.manual_seed(0)
        model = Noisy()
        logs = []
        train(model, data, _config(6), tmp_path / name, meta, on_log=lambda s, l: logs.append(l),
              speed=_speed(**opts))
        out[name] = logs
    assert [r["t_mean"] for r in out["eager"]] == [r["t_mean"] for r in out["inductor"]]  # same draws
    assert [r["loss"] for r in out["inductor"]] == pytest.approx([r["loss"] for r in out["eager"]], rel=1e-5)


def test_resume_with_fast_options_is_bit_exact(toy_data, tmp_path):
    full_losses, _, full, res_full = _run(toy_data, tmp_path / "full", **FAST)
    _run(toy_data, tmp_path / "split", steps=10, **FAST)
    losses, _, resumed, res = _run(toy_data, tmp_path / "split", seed=99, **FAST)
    assert res.resumed_from == 10 and res.step == 20
    assert losses == full_losses[10:]
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    for k, v in res_full.ema.state_dict().items():
        assert torch.equal(v, res.ema.state_dict()[k]), k
    steps = [json.loads(x)["step"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 21))


def test_resume_may_change_speed_options(toy_data, reference, tmp_path):
    """Speed options are resumable changes: a plain run continues with the fast ones (and the optimiser really
    switches kernel, although the saved state says otherwise), agreeing with the plain run to float tolerance."""
    ref_losses, init, ref_model, _ = reference
    _run(toy_data, tmp_path, steps=10)
    losses, _, model, res = _run(toy_data, tmp_path, **FAST)
    assert res.resumed_from == 10
    assert losses == pytest.approx(ref_losses[10:], rel=1e-4)
    assert _weight_rel_diff(model, ref_model, init) < 1e-3
    saved = load_checkpoint(res.checkpoint).optimizer_state()
    assert saved["param_groups"][0]["fused"] is True  # the continuation ran the fused kernel


def test_set_adam_impl_after_load():
    p = [nn.Parameter(torch.ones(3))]
    plain = torch.optim.Adam(p, lr=0.1)
    p[0].grad = torch.ones(3)
    plain.step()
    fused = torch.optim.Adam(p, lr=0.1, fused=True)
    fused.load_state_dict(plain.state_dict())
    assert fused.param_groups[0]["fused"] is None  # load_state_dict brought the saved run's flags back
    fast_train.set_adam_impl(fused, "fused")
    assert fused.param_groups[0]["fused"] is True and fused.param_groups[0]["foreach"] is None
    fast_train.set_adam_impl(fused, "foreach")
    assert fused.param_groups[0]["fused"] is None and fused.param_groups[0]["foreach"] is True
    with pytest.raises(ValueError, match="adam_impl"):
        fast_train.set_adam_impl(fused, "apex")


class NaNAfter(nn.Module):
    def __init__(self, bad_step: int):
        super().__init__()
        self.lin = nn.Linear(4, 1)
        self.calls = 0
        self.bad_step = bad_step

    def loss(self, batch):
        self.calls += 1
        loss = (self.lin(batch[:, 0]) ** 2).mean()
        if self.calls >= self.bad_step:
            loss = loss * float("nan")
        return loss, {}


def test_deferred_nan_check_names_first_bad_step(tmp_path):
    torch.manual_seed(0)
    model = NaNAfter(bad_step=17)
    data = make_windows([torch.randn(12, 4) for _ in range(4)], 4)
    cfg = _config(50, checkpoint_every=5, log_every=10)
    with pytest.raises(NonFiniteLossError, match="at step 17") as e:
        train(model, data, cfg, tmp_path / "run", CheckpointMeta("nan", {}, "d", "h"), speed=_speed(sync_every=4))
    assert e.value.step == 17 and "step_00000015" in str(e.value)
    assert model.calls == 20  # read back at step 20 (sync_every and checkpoint_every): after 3 more steps
    assert latest_checkpoint(tmp_path / "run").name == "step_00000015"  # nothing saved after the bad step
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10]


def test_option_names_and_values_validated(tmp_path):
    for bad, match in [(dict(adam_impl="apex"), "adam_impl must be one of default, foreach, fused"),
                       (dict(sync_every=0), "sync_every"), (dict(compile_mode="fast"), "compile_mode"),
                       (dict(compile="yes"), "compile must be")]:
        with pytest.raises(ValueError, match=match):
            _speed(**bad)
        with pytest.raises(TypeError):  # no longer a training-config field
            TrainConfig(**bad)
    with pytest.raises(ValueError, match="unknown speed option.*'fused_adam'.*valid: adam_impl"):
        fast_train.with_speed_options(None, fused_adam=True)
    with pytest.raises(ValueError, match="unknown speed option.*'lr'"):
        fast_train.with_speed_options(_speed(), lr=1.0)
    assert fast_train.with_speed_options(None, adam_impl="fused").adam_impl == "fused"
    with pytest.raises(ValueError, match="unknown speed option.*'lr'"):
        PRESETS["smoke"].with_speed_options(lr=1.0)
    with pytest.raises(ValueError, match="compile_backend 'nope' is not a torch.compile backend"):
        train(NaNAfter(10**6), torch.randn(8, 2, 4), _config(2), tmp_path, CheckpointMeta("nan", {}, "d", "h"),
              speed=_speed(compile=True, compile_backend="nope"))


def test_speed_options_stay_out_of_checkpoint_keys():
    assert {f.name for f in dataclasses.fields(TrainConfig)} == set(ORIGINAL_TRAIN_FIELDS)
    assert fast_train.SPEED_OPTIONS == ("adam_impl", "compile", "compile_backend", "compile_mode", "sync_every",
                                        "unet_layout")
    for preset in PRESETS.values():
        key = preset.key()
        assert set(key["train"]) == set(ORIGINAL_TRAIN_FIELDS) - set(RESUMABLE_CHANGES)
        fast = preset.with_speed_options(**FAST)
        assert fast.key() == key and fast.train == preset.train and fast.train_speed() == _speed(**FAST)
        # a record's preset names the options among the training fields, as when they were TrainConfig fields
        assert list(fast.as_dict()["train"]) == [*ORIGINAL_TRAIN_FIELDS, *fast_train.SPEED_OPTIONS]
        assert fast.as_dict()["train"]["adam_impl"] == "fused" and preset.as_dict()["train"]["adam_impl"] == "default"
        assert preset.with_speed_options(sync_every=1) == preset  # the default options are no options


def test_checkpoints_record_the_options_and_old_ones_resume(toy_data, tmp_path):
    """A run given speed options writes them beside the training config (as the checkpoints of the time when they
    were TrainConfig fields did); such a checkpoint resumes under the plain loop, bit-exact on the CPU."""
    full_losses, _, full, _ = _run(toy_data, tmp_path / "full")
    _run(toy_data, tmp_path / "split", steps=10, adam_impl="foreach", unet_layout="channels_first")
    saved = load_checkpoint(latest_checkpoint(tmp_path / "split")).config["train_config"]
    assert set(saved) == {*ORIGINAL_TRAIN_FIELDS, *fast_train.SPEED_OPTIONS} and saved["adam_impl"] == "foreach"
    problem, data = toy_data
    torch.manual_seed(0)
    planner = DexHandDiff(DexHandDiffConfig(**TINY), problem)
    planner.fit_normalizers(data)
    meta = CheckpointMeta("dexhanddiff", planner.config, data.dataset_id, data.dataset_hash, "test")
    res = train(planner, planner.training_data(data), _config(20), tmp_path / "split", meta)  # no speed object
    assert res.resumed_from == 10
    for k, v in full.state_dict().items():
        assert torch.equal(v, planner.state_dict()[k]), k
    assert "adam_impl" not in load_checkpoint(res.checkpoint).config["train_config"]  # the plain loop records none


def test_training_loop_does_not_load_the_speed_layer():
    import subprocess
    import sys

    code = ("import sys, methods.training, methods.planner, methods.dexhanddiff; "
            "print(sorted(m for m in sys.modules if m.startswith('methods.accel')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_sampler_index_stream_unchanged_by_non_blocking():
    data = {"x": torch.arange(50.0)[:, None]}
    a, b = BatchSampler(data, 7, seed=2), BatchSampler(data, 7, seed=2, non_blocking=True)
    assert not b.non_blocking  # CPU data: nothing to overlap
    for _ in range(3):
        assert torch.equal(a.sample()["x"], b.sample()["x"])


def test_benchmark_measure_smoke():
    """bench.perf.train_speed.measure on a tiny model: one record per variant (+ best), equal losses, named options."""
    from bench.perf.train_speed import measure

    with pytest.raises(ValueError, match="unknown variant.*fast; valid: eager"):
        check_variants(["eager", "fast"])
    assert check_variants(["adam_fused"]) == ["eager", "adam_fused"]
    recs = measure(["diffuser"], steps=2, threads=1, device="cpu",
                   variants=["adam_foreach", "sync_every", "time_major"],
                   warmup=1, chunk=1, data="synthetic", batch_size=8,
                   planner_overrides=dict(dim=8, dim_mults=(1, 2), horizon=8, inv_dyn_hidden=32))
    by = {(r["variant"], r["phase"]): r for r in recs}
    assert {("eager", 1), ("adam_foreach", 1), ("sync_every", 1)} <= set(by) and ("best", 2) in by
    for key in [("eager", 1), ("adam_foreach", 1), ("sync_every", 1)]:
        r = by[key]
        assert r["loss_bit_identical"] and r["loss_equal"] and r["param_rel_diff"] == 0.0
        assert r["steps_per_s"] > 0 and r["timed_steps"] == 2 and len(r["losses"]) == 3
        assert {"method", "variant", "steps_per_s", "speedup_vs_eager", "loss_max_abs_diff", "threads", "device",
                "torch_version", "compile_s"} <= set(r)
    assert by[("sync_every", 1)]["options"] == {"sync_every": 100}
    tm = by[("time_major", 1)]
    assert tm["options"] == {"unet_layout": "time_major"} and tm["loss_equal"] and tm["loss_max_rel_diff"] < 1e-5
