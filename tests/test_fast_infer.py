"""The denoiser's inference backends: the default traced graph gives the eager module's outputs bit for bit, follows
weight changes, stays out of checkpoints and copies, and bad backend names are refused."""
from __future__ import annotations

import copy

import pytest
import torch

from bench.efficiency import build_timing_planner
from bench.presets import get_preset
from bench.profile_methods import reset_state
from bench.tasks import get_task
from methods.backbone.fast_infer import ENV_VAR, TracedDenoiser, default_backend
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
        planner.diffusion.set_inference_backend("eager")
        ref = _plan(planner, og, sampler, steps)
        planner.diffusion.set_inference_backend("jit")
        fast = _plan(planner, og, sampler, steps)
        assert torch.equal(fast.actions, ref.actions), (sampler, steps)
        assert (fast.states is None and ref.states is None) or torch.equal(fast.states, ref.states)
    assert sorted(planner.state_dict()) == keys, "the traced graphs must not enter the checkpoint"
    twin = copy.deepcopy(planner)  # copies carry no graphs, and still plan the same
    assert torch.equal(_plan(twin, og, "ddpm", 5).actions, _plan(planner, og, "ddpm", 5).actions)
    planner.train()
    assert planner.diffusion._denoiser() is planner.diffusion.model


def test_backend_names_are_checked(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert default_backend() == "jit"
    monkeypatch.setenv(ENV_VAR, "eager")
    assert default_backend() == "eager"
    monkeypatch.setenv(ENV_VAR, "turbo")
    with pytest.raises(ValueError, match="valid: eager, jit, inductor"):
        default_backend()
    with pytest.raises(ValueError, match="unknown denoiser backend 'fast'"):
        _ = build_timing_planner("diffuser", get_task("door_open30"), get_preset("smoke"), "cpu") \
            .diffusion.set_inference_backend("fast")
