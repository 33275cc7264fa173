"""The time-major training path of TemporalUnet (methods.accel.time_major): every layer kind against the native
convolution (values and all gradients), the whole network against its channels-first forward, the one-exponential
Mish, and the layer benchmark; training with ``unet_layout="time_major"`` against the plain loop is in
tests/methods/accel/test_train.py. Speed is bench.perf.train_speed's job."""
from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from methods.accel import train as fast_train
from methods.accel import time_major as tm
from methods.backbone.unet import TemporalUnet


@pytest.fixture
def always_product(monkeypatch):
    """Every convolution that can run as per-position products does (the rule would keep small ones native)."""
    monkeypatch.setattr(tm, "MAX_PRODUCT_LENGTH", 10**6)
    monkeypatch.setattr(tm, "MIN_PRODUCT_WEIGHT", 0)


def _grads(layer: nn.Module, x: torch.Tensor, run) -> tuple[torch.Tensor, ...]:
    x = x.clone().requires_grad_()
    layer.zero_grad()
    y = run(x)
    y.backward(torch.linspace(-1, 1, y.numel(), dtype=y.dtype).reshape(y.shape))
    return (y.detach(), x.grad, layer.weight.grad.clone(), layer.bias.grad.clone())


CONV_CASES = [(nn.Conv1d, k, s, p, n)
              for k, s, p in [(5, 1, 2), (3, 2, 1), (3, 1, 1), (1, 1, 0), (4, 1, 0), (3, 1, 2)]
              for n in (1, 2, 3, 4, 8, 13) if n + 2 * p >= k]  # (lengths with at least one output position)
TRANSPOSE_CASES = [(nn.ConvTranspose1d, k, s, p, n) for k, s, p in [(4, 2, 1), (3, 2, 1), (2, 2, 0), (5, 3, 2),
                                                                    (3, 1, 1)] for n in (1, 2, 4, 7)]


@pytest.mark.parametrize("kind,kernel,stride,padding,length", CONV_CASES + TRANSPOSE_CASES)
def test_layer_matches_native(always_product, kind, kernel, stride, padding, length):
    """Values and input, weight and bias gradients, in float64."""
    torch.manual_seed(length)
    layer = kind(6, 5, kernel, stride=stride, padding=padding).double()
    x = torch.randn(3, 6, length, dtype=torch.float64)
    ref = _grads(layer, x, lambda v: layer(v))
    got = _grads(layer, x, lambda v: tm.conv(layer, v.transpose(1, 2)).transpose(1, 2))
    for r, g in zip(ref, got):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)


def test_conv_plan_skips_padding_taps():
    # length 4, kernel 5, padding 2: the edge positions read 3 real inputs, the inner ones 4 (14 of 20 taps)
    assert tm.conv_plan(4, 5, 1, 2) == ((0, 3, 2), (0, 4, 1), (0, 4, 0), (1, 3, 0))
    assert sum(n for _, n, _ in tm.conv_plan(4, 5, 1, 2)) == 14
    assert tm.conv_plan(8, 3, 2, 1)[0] == (0, 2, 1)  # stride 2: the first window starts in the padding


def test_product_rule_is_fixed_on_shapes():
    assert tm.uses_product(256, 256, 5, 4) and tm.uses_product(128, 128, 5, 8)
    assert not tm.uses_product(256, 256, 5, 16)  # long inputs stay native
    assert not tm.uses_product(32, 32, 5, 8)  # so do narrow layers


def test_unsupported_padding_is_refused():
    layer = nn.Conv1d(3, 3, 3, padding=1, padding_mode="circular")
    with pytest.raises(ValueError, match="zero-padded"):
        tm.conv(layer, torch.randn(1, 4, 3))


def test_mish_matches_native_values_and_gradient():
    x = torch.cat([torch.linspace(-30, 30, 2001), torch.tensor([-1e4, -100.0, -20.0, 0.0, 19.99, 20.0, 20.01, 1e4])])
    a = x.clone().requires_grad_()
    b = x.clone().requires_grad_()
    ya, yb = tm.mish(a), F.mish(b)
    torch.testing.assert_close(ya, yb, rtol=1e-6, atol=1e-6)
    ya.sum().backward()
    yb.sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)
    assert torch.isfinite(ya).all() and torch.isfinite(a.grad).all()
    xd = torch.randn(40, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(tm.mish, (xd,))


@pytest.mark.parametrize("cond_dim", [None, 5])
@pytest.mark.parametrize("product", [False, True], ids=["rule", "all_products"])
def test_network_matches_channels_first(monkeypatch, cond_dim, product):
    """Same outputs and gradients (input and every parameter) as the channels-first forward, float32."""
    if product:
        monkeypatch.setattr(tm, "MAX_PRODUCT_LENGTH", 10**6)
        monkeypatch.setattr(tm, "MIN_PRODUCT_WEIGHT", 0)
    torch.manual_seed(0)
    net = TemporalUnet(11, dim=16, dim_mults=(1, 2, 4), cond_dim=cond_dim)
    for horizon in (4, 16):
        x = torch.randn(3, horizon, 11)
        t = torch.tensor([0, 7, 19])
        cond = torch.randn(3, cond_dim) if cond_dim else None
        mask = torch.tensor([1, 0, 1]) if cond_dim else None
        results = []
        for layout in tm.LAYOUTS:
            net.zero_grad()
            xi = x.clone().requires_grad_()
            with tm.enabled(net, layout):
                y = net(xi, t, cond, mask)
            y.backward(torch.cos(torch.arange(y.numel(), dtype=y.dtype)).reshape(y.shape))
            grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in net.parameters()]
            results.append((y.detach(), xi.grad, grads))
        (y0, gx0, g0), (y1, gx1, g1) = results
        assert net.layout == "channels_first"
        torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(gx1, gx0, rtol=1e-4, atol=1e-5)
        for a, b in zip(g1, g0):
            assert float((a - b).norm()) <= 1e-4 * float(b.norm()) + 1e-6


def test_enabled_restores_the_layout_and_names_valid_ones():
    outer = nn.Sequential(TemporalUnet(5, dim=8, dim_mults=(1, 2)))
    with pytest.raises(RuntimeError, match="boom"):
        with tm.enabled(outer):
            assert outer[0].layout == "time_major"
            raise RuntimeError("boom")
    assert outer[0].layout == "channels_first"
    with pytest.raises(ValueError, match="channels_first, time_major"):
        with tm.enabled(outer, "nhwc"):
            pass


def test_speed_option_is_validated_and_no_training_field():
    from methods.training import TrainConfig

    assert "unet_layout" in fast_train.SPEED_OPTIONS
    assert "unet_layout" not in {f.name for f in dataclasses.fields(TrainConfig)}
    with pytest.raises(ValueError, match="unet_layout must be one of channels_first, time_major"):
        fast_train.SpeedOptions(unet_layout="nhwc")


def test_layer_benchmark_writes_every_layer(tmp_path):
    """bench.perf.time_major_layers on a small batch: one row per distinct convolution, with the path the rule takes."""
    import json

    from bench.perf import time_major_layers

    out = tmp_path / "layers.json"
    assert time_major_layers.main(["--json", str(out), "--batch", "2", "--rounds", "1"]) == 0
    rec = json.loads(out.read_text())
    layers = rec["layers"]
    from bench.perf.conv_gemm import conv_calls, paper_unet

    assert sum(r["calls"] for r in layers) == len(conv_calls(paper_unet(), 32, 1)) == 47  # every conv call
    assert {r["path"] for r in layers} == {"linear", "native", "product"}
    assert all(r["native_ms"] > 0 and r["product_ms"] > 0 for r in layers)
    assert rec["mish"]["elements"] == 2 * 4 * 256 and rec["rule"]["max_product_length"] == tm.MAX_PRODUCT_LENGTH


def test_compiles_as_one_graph(always_product):
    """torch.compile sees the time-major forward whole (no graph break: the products avoid a strided out= there),
    and the compiled loss and gradients equal the eager time-major ones."""
    import torch._dynamo

    torch.manual_seed(0)
    net = TemporalUnet(7, dim=8, dim_mults=(1, 2))
    x, t = torch.randn(2, 8, 7), torch.tensor([3, 9])
    explained = torch._dynamo.explain(lambda a, b: tm.forward(net, a, b))(x, t)
    assert explained.graph_break_count == 0 and explained.graph_count == 1
    compiled = torch.compile(lambda a, b: tm.forward(net, a, b), backend="aot_eager")
    y_eager, y_comp = tm.forward(net, x, t), compiled(x, t)
    torch.testing.assert_close(y_comp, y_eager)
    g_eager = torch.autograd.grad(y_eager.square().sum(), list(net.parameters()))
    g_comp = torch.autograd.grad(y_comp.square().sum(), list(net.parameters()))
    for a, b in zip(g_comp, g_eager):
        torch.testing.assert_close(a, b)
