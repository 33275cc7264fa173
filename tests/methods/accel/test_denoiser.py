"""The denoiser's inference backends: the default traced graph gives the eager module's outputs bit for bit, follows
weight changes, stays out of checkpoints and copies, and bad backend names are refused; the named "gemm" backend
(the U-Net run time-major, convolutions as matrix products) gives them to float rounding, and its size rule for
other denoisers picks the wide, short layers; a sampling loop checks the weights once."""
from __future__ import annotations

import copy
import json

import pytest
import torch

from bench.perf.efficiency import build_timing_planner
from bench.presets import get_preset
from bench.perf.profile_methods import reset_state
from bench.tasks import get_task
from methods.accel import accelerate, backends, gemm_conv, time_major
from methods.accel.denoiser import TracedDenoiser, default_backend, make_backend
from methods.backbone.unet import TemporalUnet


def _unet(cond_dim=None, seed=0):
    torch.manual_seed(seed)
    return TemporalUnet(12, dim=16, dim_mults=(1, 2, 4), cond_dim=cond_dim).eval()


@torch.no_grad()
def test_traced_unet_is_bitwise_eager_across_timesteps_shapes_and_conditioning():
    net = _unet(cond_dim=5)
    fast = TracedDenoiser(net)
    for b, h in [(1, 8), (3, 16), (1, 8)]:
        for t in ([0] * b, [999] * b, list(range(b))):
            x = torch.randn(b, h, 12)
            tt = torch.tensor(t)
            cond = torch.randn(b, 5)
            mask = torch.tensor([i % 2 == 0 for i in range(b)])
            assert torch.equal(fast(x, tt), net(x, tt))
            assert torch.equal(fast(x, tt, cond=cond), net(x, tt, cond=cond))
            assert torch.equal(fast(x, tt, cond=cond, cond_mask=mask), net(x, tt, cond=cond, cond_mask=mask))
    assert torch.equal(fast(x, 7), net(x, 7)), "an int timestep is broadcast like the module does"
    assert len(fast._graphs) == 2 * 3  # two input shapes x three signatures; repeats reuse their graph


@torch.no_grad()
def test_traced_graph_follows_new_weights():
    net, other = _unet(seed=0), _unet(seed=1)
    fast = TracedDenoiser(net)
    x, t = torch.randn(2, 8, 12), torch.tensor([5, 50])
    before = fast(x, t)
    net.load_state_dict(other.state_dict())  # in-place copies: the frozen graph is stale now
    after = fast(x, t)
    assert not torch.equal(before, after)
    assert torch.equal(after, other(x, t))
    with torch.enable_grad():  # an optimiser step also changes the weights in place
        opt = torch.optim.SGD(net.parameters(), lr=0.1)
        net(x, t).square().mean().backward()
        opt.step()
    assert torch.equal(fast(x, t), net(x, t))


def test_untraceable_module_falls_back_to_eager_with_a_warning():
    class Branchy(torch.nn.Module):
        def forward(self, x, t):
            raise_if = torch.jit.is_tracing()
            if raise_if:
                raise RuntimeError("no tracing here")
            return x * 2

    fast = TracedDenoiser(Branchy())
    x = torch.ones(1, 4, 3)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        assert torch.equal(fast(x, torch.zeros(1)), x * 2)
    assert torch.equal(fast(x, torch.zeros(1)), x * 2)  # remembered: no second trace, no second warning


def _plan(planner, og, sampler, steps):
    obs, goal = og
    gen = torch.Generator().manual_seed(3)
    return planner.plan(obs, goal, history=obs[:, None], sampler=sampler, steps=steps, generator=gen, horizon=8)


@pytest.mark.parametrize("method,task_id", [("dexhanddiff", "door_open30"), ("decision_diffuser", "door_open90"),
                                            ("diffusion_policy", "pen_full")])
def test_planners_plan_bit_for_bit_like_eager(method, task_id):
    task = get_task(task_id)
    planner = build_timing_planner(method, task, get_preset("smoke"), "cpu")
    o, g = reset_state(task)
    og = (torch.as_tensor(o[None], dtype=torch.float32).repeat(2, 1),
          torch.as_tensor(g[None], dtype=torch.float32).repeat(2, 1))
    keys = sorted(planner.state_dict())
    for sampler, steps in [("ddpm", 5), ("dpmsolver++", 3)]:
        accelerate(planner, denoiser="eager")
        ref = _plan(planner, og, sampler, steps)
        accelerate(planner, denoiser="jit")
        fast = _plan(planner, og, sampler, steps)
        assert torch.equal(fast.actions, ref.actions), (sampler, steps)
        assert (fast.states is None and ref.states is None) or torch.equal(fast.states, ref.states)
    assert sorted(planner.state_dict()) == keys, "the traced graphs must not enter the checkpoint"
    twin = copy.deepcopy(planner)  # copies carry no graphs, and still plan the same
    assert torch.equal(_plan(twin, og, "ddpm", 5).actions, _plan(planner, og, "ddpm", 5).actions)
    planner.train()
    assert planner.diffusion._denoiser() is planner.diffusion.model


def test_backend_names_are_checked():
    assert default_backend() == "jit"
    with pytest.raises(ValueError, match="valid: eager, jit, gemm, inductor"):
        make_backend("turbo", None)
    with pytest.raises(ValueError, match="unknown denoiser backend 'fast'"):
        accelerate(build_timing_planner("diffuser", get_task("door_open30"), get_preset("smoke"), "cpu"),
                   denoiser="fast")


@pytest.fixture
def gemm_everywhere(monkeypatch):
    """The size rule switched off: every convolution call runs as the product."""
    monkeypatch.setattr(gemm_conv, "MIN_WEIGHT", 0)
    monkeypatch.setattr(gemm_conv, "MIN_WEIGHT_ONE_ROW", 0)
    monkeypatch.setattr(gemm_conv, "MAX_ROWS", 1 << 30)
    monkeypatch.setattr(gemm_conv, "MAX_ROWS_BATCHED", 1 << 30)


def _conv_layers():
    """Convolutions of every kind the rewrites handle: kernels 1-5, strides 1-2, with and without bias, transposed."""
    torch.manual_seed(0)
    return [torch.nn.Conv1d(5, 7, 5, padding=2), torch.nn.Conv1d(6, 4, 3, stride=2, padding=1),
            torch.nn.Conv1d(8, 3, 1), torch.nn.Conv1d(3, 5, 5, stride=2, padding=2), torch.nn.Conv1d(4, 4, 4),
            torch.nn.Conv1d(4, 2, 3, bias=False), torch.nn.ConvTranspose1d(4, 5, 4, stride=2, padding=1),
            torch.nn.ConvTranspose1d(3, 3, 3, stride=1, padding=1, bias=False)]


@torch.no_grad()
def test_gemm_layers_equal_the_convolutions(gemm_everywhere):
    layers = _conv_layers()
    checked = 0
    for layer in layers:
        fast = gemm_conv.gemm_copy(torch.nn.Sequential(layer))[0]
        assert type(fast) in (gemm_conv.GemmConv1d, gemm_conv.GemmConvTranspose1d)
        for b in (1, 3):
            for length in (1, 2, 3, 4, 7, 8, 16):
                x = torch.randn(b, layer.in_channels, length)
                try:
                    ref = layer(x)
                except RuntimeError:  # too short for this kernel: nothing to compare
                    continue
                out = fast(x)
                assert out.shape == ref.shape
                torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
                checked += gemm_conv.uses_gemm(fast, x.shape)  # (one row without padding-only taps: native)
    assert checked > 60
    with pytest.raises(ValueError, match="groups=1"):
        gemm_conv.GemmConv1d(torch.nn.Conv1d(4, 4, 3, groups=2))
    grouped = torch.nn.Sequential(torch.nn.Conv1d(4, 4, 3, groups=2))
    assert type(gemm_conv.gemm_copy(grouped)[0]) is torch.nn.Conv1d, "unsupported layers stay as they are"


def test_gemm_rule_picks_wide_short_layers():
    net = gemm_conv.gemm_copy(TemporalUnet(67, dim=32, dim_mults=(1, 2, 4, 8)))
    mods = dict(net.named_modules())
    mid, head, res = mods["mid1.block1.conv"], mods["head.0.conv"], mods["ups.0.0.residual"]
    assert gemm_conv.uses_gemm(mid, (1, 256, 4))  # 256 x 256 x 5 at 4 rows: the biggest win measured
    assert gemm_conv.uses_gemm(mid, (1, 256, 1))  # one row, but 4 of the 5 taps only read padding
    assert not gemm_conv.uses_gemm(mid, (1, 256, 16)), "many rows: the native convolution"
    assert not gemm_conv.uses_gemm(head, (1, 32, 8)), "a narrow layer: the native convolution"
    assert gemm_conv.uses_gemm(res, (1, 512, 4)) and not gemm_conv.uses_gemm(res, (1, 512, 1))
    assert gemm_conv.uses_gemm(head, (10, 32, 8)), "batch > 1 (oneDNN natively): the product up to 128 rows"
    assert not gemm_conv.uses_gemm(head, (10, 32, 32))
    assert not gemm_conv.uses_gemm(torch.nn.Conv1d(256, 256, 5), (1, 256, 4)), "only wrapped layers"


@torch.no_grad()
def test_gemm_backend_matches_eager_and_follows_weights(gemm_everywhere):
    net = _unet(cond_dim=5)
    fast = make_backend("gemm", net)
    assert isinstance(fast, TracedDenoiser) and fast.name == "gemm"
    for b, h in [(1, 8), (3, 16)]:
        x, t, cond = torch.randn(b, h, 12), torch.arange(b), torch.randn(b, 5)
        torch.testing.assert_close(fast(x, t), net(x, t), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fast(x, t, cond=cond), net(x, t, cond=cond), rtol=1e-5, atol=1e-5)
    plain = TracedDenoiser(net)
    plain(x, t)

    def kinds(traced):
        return [n.kind() for n in next(iter(traced._graphs.values())).graph.nodes()]

    assert "aten::addmm" in kinds(fast)
    assert kinds(fast).count("aten::size") == kinds(plain).count("aten::size"), \
        "the products' shapes are constants of the per-shape trace, not recorded shape arithmetic"
    net.load_state_dict(_unet(cond_dim=5, seed=1).state_dict())
    torch.testing.assert_close(fast(x, t), net(x, t), rtol=1e-5, atol=1e-5)


@torch.no_grad()
def test_time_major_convs_equal_the_convolutions_in_float64():
    layers = _conv_layers()
    checked = 0
    for layer in layers:
        layer = layer.double()
        fast = time_major.TimeMajorConv(layer)
        for b in (1, 3):
            for length in (1, 2, 3, 4, 7, 8, 16):
                x = torch.randn(b, layer.in_channels, length, dtype=torch.float64)
                try:
                    ref = layer(x)
                except RuntimeError:  # too short for this kernel: nothing to compare
                    continue
                out = fast(x.transpose(1, 2).contiguous())  # time-major in, time-major out
                torch.testing.assert_close(out.transpose(1, 2), ref, rtol=1e-10, atol=1e-12)
                checked += 1
    assert checked > 90
    for bad in (torch.nn.Conv1d(4, 4, 3, groups=2), torch.nn.Conv1d(4, 4, 3, dilation=2),
                torch.nn.Conv1d(4, 4, 3, padding="same"), torch.nn.Conv1d(4, 4, 3, padding_mode="circular", padding=1)):
        with pytest.raises(ValueError, match="groups=1"):
            time_major.TimeMajorConv(bad)


@torch.no_grad()
def test_gemm_unet_is_the_network_with_conditioning():
    net = _unet(cond_dim=5)  # (float32 only: the time embedding is computed in float32)
    fast = time_major.TimeMajorUnet(net, frozen=True)
    for b, h in [(1, 4), (1, 8), (3, 16)]:
        x, t = torch.randn(b, h, 12), torch.arange(b) * 97
        cond = torch.randn(b, 5)
        mask = torch.tensor([i % 2 == 0 for i in range(b)])
        for kwargs in ({}, {"cond": cond}, {"cond": cond, "cond_mask": mask}):
            torch.testing.assert_close(fast(x, t, **kwargs), net(x, t, **kwargs), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="horizon 6"):
        fast(torch.randn(1, 6, 12), torch.zeros(1, dtype=torch.long))


def test_gemm_backend_runs_the_unet_time_major_and_other_denoisers_layer_by_layer():
    class OwnUnet(TemporalUnet):  # a user's subclass may change the forward: only its layers are rewritten
        pass

    rewritten = gemm_conv.gemm_rewrite(_unet())
    assert type(rewritten) is time_major.TimeMajorUnet and rewritten.frozen
    own = gemm_conv.gemm_rewrite(OwnUnet(12, dim=16, dim_mults=(1, 2, 4)))
    assert type(own) is OwnUnet and any(type(m) is gemm_conv.GemmConv1d for m in own.modules())


@torch.no_grad()
def test_a_sampling_loop_checks_the_weights_once(monkeypatch):
    from methods.backbone.diffusion import DiffusionConfig, GaussianDiffusion

    net = _unet()
    diffusion = GaussianDiffusion(net, DiffusionConfig(num_train_timesteps=20)).eval()
    fast = make_backend("jit", net)
    diffusion.set_accelerators(fast)
    calls = []
    weights = TracedDenoiser._weights
    monkeypatch.setattr(TracedDenoiser, "_weights", lambda self: calls.append(1) or weights(self))
    first = diffusion.sample(2, 8, num_inference_steps=5, generator=torch.Generator().manual_seed(0)).trajectory
    assert len(calls) == 1, "one check on entering the loop, none per step"
    net.load_state_dict(_unet(seed=1).state_dict())  # between loops: the next loop sees the new weights
    second = diffusion.sample(2, 8, num_inference_steps=5, generator=torch.Generator().manual_seed(0)).trajectory
    diffusion.set_accelerators(None)
    eager = diffusion.sample(2, 8, num_inference_steps=5, generator=torch.Generator().manual_seed(0)).trajectory
    assert torch.equal(second, eager) and not torch.equal(first, second)
    assert fast._fixed == 0
    fast(torch.randn(1, 8, 12), 3)
    assert len(calls) == 3, "outside a loop every call checks"


@pytest.mark.parametrize("method,task_id", [("dexhanddiff", "door_open30"), ("diffusion_policy", "pen_full")])
def test_gemm_plans_match_eager_to_float_rounding(method, task_id, gemm_everywhere):
    task = get_task(task_id)
    planner = build_timing_planner(method, task, get_preset("smoke"), "cpu")
    o, g = reset_state(task)
    og = (torch.as_tensor(o[None], dtype=torch.float32).repeat(2, 1),
          torch.as_tensor(g[None], dtype=torch.float32).repeat(2, 1))
    for sampler, steps in [("ddpm", 5), ("dpmsolver++", 3)]:
        accelerate(planner, denoiser="eager")
        ref = _plan(planner, og, sampler, steps)
        accelerate(planner, denoiser="gemm")
        fast = _plan(planner, og, sampler, steps)
        # rounding differences pass through the guidance's gradient steps: 2.4e-4 was the largest state
        # difference seen here (door, physical units), so the tolerance is 1e-3
        torch.testing.assert_close(fast.actions, ref.actions, rtol=1e-3, atol=1e-3)
        if ref.states is not None:
            torch.testing.assert_close(fast.states, ref.states, rtol=1e-3, atol=1e-3)
    assert backends(planner) == {"denoiser": "gemm", "guide": "graph"}


def test_conv_gemm_benchmark_writes_the_network_record(tmp_path):
    from bench.perf import conv_gemm

    out = tmp_path / "conv_gemm.json"
    with pytest.raises(SystemExit):
        conv_gemm.main(["--json", str(out), "--net-rounds", "1"])
    assert conv_gemm.main(["--json", str(out), "--horizons", "8", "--net-rounds", "2", "--skip-layers"]) == 0
    (net,) = json.loads(out.read_text())["network"]
    assert {"eager", "jit", "gemm", "gemm_layers"} <= set(net) and net["horizon"] == 8
    assert net["jit"]["max_abs_diff_vs_eager"] == 0.0, "jit is bitwise"
    assert 0 < net["gemm"]["max_abs_diff_vs_eager"] < 1e-4 and net["gemm_layers"]["max_abs_diff_vs_eager"] < 1e-4
