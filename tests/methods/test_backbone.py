"""The shared backbone: U-Net, normaliser, diffusion sampling (samplers, inpainting, guidance, CFG, seeding)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from methods.backbone import (
    SAMPLERS,
    DiffusionConfig,
    GaussianDiffusion,
    Guidance,
    Normalizer,
    TemporalUnet,
    count_parameters,
    make_inpaint,
    make_loss_weights,
)

D = 4  # transition dim of the toy problems
H = 8


def tiny_unet(transition_dim: int = D, cond_dim: int | None = None, seed: int = 0) -> TemporalUnet:
    torch.manual_seed(seed)
    return TemporalUnet(transition_dim, dim=8, dim_mults=(1, 2), cond_dim=cond_dim)


def toy_batch(n: int, generator: torch.Generator) -> torch.Tensor:
    """Straight lines through time: x[t, d] = a_d + b_d * (t / H), |x| < 1 (already 'normalised')."""
    a = torch.rand(n, 1, D, generator=generator) - 0.5
    b = torch.rand(n, 1, D, generator=generator) - 0.5
    t = torch.linspace(0, 1, H)[None, :, None]
    return a + b * t


def train_steps(diffusion: GaussianDiffusion, steps: int, make_batch, lr: float = 3e-3) -> list[float]:
    opt = torch.optim.Adam(diffusion.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss, _ = diffusion.loss(make_batch())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


@pytest.fixture(scope="module")
def trained():
    """A tiny x0-prediction model trained ~200 steps on the line distribution."""
    torch.manual_seed(0)
    diff = GaussianDiffusion(tiny_unet())
    g = torch.Generator().manual_seed(1)
    losses = train_steps(diff, 200, lambda: toy_batch(64, g))
    diff.eval()
    return diff, losses


@pytest.fixture(scope="module")
def trained_cfg():
    """A tiny conditional model (cond = the line's offset a) trained with condition dropout."""
    torch.manual_seed(0)
    diff = GaussianDiffusion(tiny_unet(cond_dim=D), DiffusionConfig(cond_drop_prob=0.25))
    g = torch.Generator().manual_seed(2)

    def batch():
        x = toy_batch(64, g)
        return {"x": x, "cond": x[:, 0]}

    train_steps(diff, 150, batch)
    diff.eval()
    return diff


# ----------------------------------------------------------------------------------------------------------------
# U-Net
# ----------------------------------------------------------------------------------------------------------------
def test_param_count_paper_size():
    model = TemporalUnet(67, dim=32, dim_mults=(1, 2, 4, 8))  # door: state + action
    n = count_parameters(model)
    assert round(n / 1e6, 2) == 3.97, n
    assert n == 3_968_227


@pytest.mark.parametrize("horizon", [2, 4, 8, 16, 32])
def test_shapes_several_horizons(horizon):
    model = tiny_unet()
    x = torch.randn(3, horizon, D)
    assert model(x, torch.tensor([0, 5, 19])).shape == (3, horizon, D)
    assert model(x, 7).shape == (3, horizon, D)  # scalar timestep broadcasts
    cmodel = tiny_unet(cond_dim=5)
    assert cmodel(x, 3, cond=torch.randn(3, 5)).shape == (3, horizon, D)


@pytest.mark.parametrize("horizon", [8, 32])
def test_shapes_four_levels(horizon):
    model = TemporalUnet(D, dim=8, dim_mults=(1, 2, 4, 8))
    assert model(torch.randn(2, horizon, D), 1).shape == (2, horizon, D)


@pytest.mark.parametrize("horizon", [3, 7, 12, 0])
def test_bad_horizon_raises(horizon):
    model = TemporalUnet(D, dim=8, dim_mults=(1, 2, 4, 8))
    with pytest.raises(ValueError, match="multiple of 8"):
        model(torch.randn(1, horizon, D), 0)


def test_cond_mask_uses_null_embedding_exactly():
    model = tiny_unet(cond_dim=3)
    with torch.no_grad():
        model.null_cond.normal_()  # a non-trivial learned null
    x, c = torch.randn(4, H, D), torch.randn(4, 3)
    c_nan = c.clone()
    c_nan[1] = float("nan")  # masked-out rows may hold anything
    mask = torch.tensor([1, 0, 1, 0])
    out = model(x, 2, cond=c_nan, cond_mask=mask)
    uncond = model(x, 2, cond=None)
    cond = model(x, 2, cond=c)
    assert torch.equal(out[[1, 3]], uncond[[1, 3]])
    assert torch.equal(out[[0, 2]], cond[[0, 2]])
    assert not torch.allclose(cond, uncond)


def test_cond_shape_checked():
    with pytest.raises(ValueError, match="cond"):
        tiny_unet(cond_dim=3)(torch.randn(2, H, D), 0, cond=torch.randn(2, 4))
    with pytest.raises(ValueError, match="without cond_dim"):
        tiny_unet()(torch.randn(2, H, D), 0, cond=torch.randn(2, 4))


# ----------------------------------------------------------------------------------------------------------------
# Normaliser
# ----------------------------------------------------------------------------------------------------------------
def _data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 5)) * np.array([1.0, 10.0, 0.01, 3.0, 1.0]) + np.array([0, 5, -2, 100, 0])
    x[:, 4] = 3.25  # a constant dimension
    return x


def test_normalizer_limits_and_gaussian():
    x = _data()
    lim = Normalizer.fit(x, "limits")
    y = lim.normalize(x)
    assert isinstance(y, np.ndarray)
    np.testing.assert_allclose(y[:, :4].min(0), -1, atol=1e-5)
    np.testing.assert_allclose(y[:, :4].max(0), 1, atol=1e-5)
    gau = Normalizer.fit(torch.tensor(x), "gaussian")
    z = gau.normalize(torch.tensor(x, dtype=torch.float32))
    assert isinstance(z, torch.Tensor)
    np.testing.assert_allclose(z[:, :4].mean(0).numpy(), 0, atol=1e-4)
    np.testing.assert_allclose(z[:, :4].std(0, unbiased=False).numpy(), 1, atol=1e-4)
    for norm in (lim, gau):
        for arr in (x, torch.tensor(x, dtype=torch.float32)):
            out = norm.normalize(arr)
            assert np.isfinite(np.asarray(out)).all()
            assert float(np.abs(np.asarray(out)[:, 4]).max()) == 0.0  # constant dim -> 0, no NaN
            back = norm.unnormalize(out)
            np.testing.assert_allclose(np.asarray(back), x, rtol=1e-5, atol=1e-4)


def test_normalizer_state_roundtrip_and_grad():
    lim = Normalizer.fit(_data(), "gaussian")
    again = Normalizer.from_state_dict({k: v.clone() for k, v in lim.state_dict().items()})
    assert again.mode_name == "gaussian" and again.dim == 5
    for k, v in lim.state_dict().items():
        assert torch.equal(v, again.state_dict()[k])
    y = torch.zeros(2, 3, 5, requires_grad=True)
    lim.unnormalize(y).sum().backward()  # differentiable, any leading shape
    assert torch.allclose(y.grad[0, 0], lim.scale)
    with pytest.raises(ValueError, match="dim 5"):
        lim.normalize(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="valid modes"):
        Normalizer.fit(_data(), "minmax")


# ----------------------------------------------------------------------------------------------------------------
# Diffusion: training loss
# ----------------------------------------------------------------------------------------------------------------
def test_loss_weights_and_inpaint_mask():
    w = make_loss_weights(H, D, action_dim=2, action_weight=10.0, discount=0.9)
    assert w.shape == (H, D) and w[0, 0] == 10 and w[0, 2] == 1 and torch.isclose(w[2, 3], torch.tensor(0.81))
    diff = GaussianDiffusion(tiny_unet(), loss_weights=w)
    x = toy_batch(4, torch.Generator().manual_seed(0))
    t, noise = torch.full((4,), 5), torch.randn(4, H, D)
    full, _ = diff.compute_loss(x, timesteps=t, noise=noise)
    zero_w = GaussianDiffusion(diff.model, loss_weights=torch.zeros(H, D))
    assert zero_w.compute_loss(x, timesteps=t, noise=noise)[0].item() == 0.0
    inp = make_inpaint((torch.ones(1, H, D, dtype=torch.bool), x), (4, H, D), "cpu")
    assert diff.compute_loss(x, inpaint=inp, timesteps=t, noise=noise)[0].item() == 0.0
    assert full.item() > 0


def test_extra_loss_hook():
    diff = GaussianDiffusion(tiny_unet())
    diff.extra_losses.append(lambda ctx: {"x0_l1": (ctx.pred_x0 - ctx.x0).abs().mean()})
    x = toy_batch(4, torch.Generator().manual_seed(0))
    total, logs = diff.loss(x)
    assert set(logs) == {"diffusion_loss", "x0_l1", "loss"}
    assert torch.isclose(total, logs["diffusion_loss"] + logs["x0_l1"])


def test_epsilon_prediction_trains_and_samples():
    torch.manual_seed(0)
    diff = GaussianDiffusion(tiny_unet(), DiffusionConfig(prediction_type="epsilon"))
    g = torch.Generator().manual_seed(3)
    losses = train_steps(diff, 60, lambda: toy_batch(64, g))
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    for s in SAMPLERS:
        out = diff.sample(2, H, sampler=s, num_inference_steps=10, generator=torch.Generator().manual_seed(0))
        assert out.trajectory.shape == (2, H, D) and torch.isfinite(out.trajectory).all()
    with pytest.raises(ValueError, match="prediction_type"):
        DiffusionConfig(prediction_type="v")


# ----------------------------------------------------------------------------------------------------------------
# Diffusion: sampling
# ----------------------------------------------------------------------------------------------------------------
def _line_residual(x: torch.Tensor) -> float:
    """RMS distance of each (item, dim) series from its least-squares line."""
    t = torch.linspace(0, 1, x.shape[1])
    A = torch.stack([torch.ones_like(t), t], 1)
    coef = torch.linalg.lstsq(A, x.permute(0, 2, 1).reshape(-1, x.shape[1]).T).solution
    fit = (A @ coef).T.reshape(x.shape[0], x.shape[2], -1).permute(0, 2, 1)
    return float(((x - fit) ** 2).mean().sqrt())


def test_tiny_model_loss_decreases(trained):
    _, losses = trained
    assert np.mean(losses[-20:]) < 0.8 * np.mean(losses[:20])


@pytest.mark.parametrize("sampler,steps", [("ddpm", 20), ("ddpm", 10), ("ddim", 20), ("ddim", 5),
                                           ("dpmsolver++", 20), ("dpmsolver++", 7)])
def test_samplers_swappable_on_one_model(trained, sampler, steps):
    diff, _ = trained
    out = diff.sample(16, H, sampler=sampler, num_inference_steps=steps,
                      generator=torch.Generator().manual_seed(0), return_trace=True)
    x = out.trajectory
    assert x.shape == (16, H, D) and torch.isfinite(x).all()
    assert out.trace.shape == (steps + 1, 16, H, D) and out.x0_trace.shape == (steps, 16, H, D)
    assert torch.equal(out.trace[-1], x)
    # samples of the trained model are near-lines (pure noise would give a residual around 0.8)
    assert _line_residual(x) < 0.1, _line_residual(x)


def test_unknown_sampler_lists_valid(trained):
    diff, _ = trained
    with pytest.raises(ValueError) as e:
        diff.sample(1, H, sampler="euler")
    for name in SAMPLERS:
        assert name in str(e.value)
    with pytest.raises(ValueError, match="dividing K=20"):
        diff.sample(1, H, sampler="ddim", num_inference_steps=7)
    with pytest.raises(ValueError, match="num_inference_steps"):
        diff.sample(1, H, sampler="ddpm", num_inference_steps=50)
    with pytest.raises(ValueError, match="multiple of 2"):
        diff.sample(1, 5)


def test_same_seed_same_plan(trained):
    diff, _ = trained
    for s in SAMPLERS:
        a = diff.sample(3, H, sampler=s, generator=torch.Generator().manual_seed(7)).trajectory
        b = diff.sample(3, H, sampler=s, generator=torch.Generator().manual_seed(7)).trajectory
        c = diff.sample(3, H, sampler=s, generator=torch.Generator().manual_seed(8)).trajectory
        assert torch.equal(a, b)
        assert not torch.equal(a, c)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_inpainting_holds_exactly(trained, sampler):
    diff, _ = trained
    s0 = torch.tensor([0.3, -0.2, 0.1, 0.05])
    goal = torch.tensor([[0.7, 0.6], [-0.4, 0.2]])  # per-item goal on dims 2:4
    spec = {0: s0, -1: (slice(2, None), goal)}
    out = diff.sample(2, H, sampler=sampler, num_inference_steps=10, inpaint=spec,
                      generator=torch.Generator().manual_seed(0), return_trace=True)
    x = out.trajectory
    assert torch.equal(x[:, 0], s0.expand(2, -1))
    assert torch.equal(x[:, -1, 2:], goal)
    assert torch.equal(out.trace[:, :, 0], s0.expand(out.trace.shape[0], 2, -1))  # held at every step
    # the same thing as a (mask, values) pair
    mask = torch.zeros(1, H, D, dtype=torch.bool)
    mask[:, 0] = True
    vals = torch.zeros(1, H, D)
    vals[:, 0] = s0
    y = diff.sample(2, H, sampler=sampler, inpaint=(mask, vals), generator=torch.Generator().manual_seed(0))
    assert torch.equal(y.trajectory[:, 0], s0.expand(2, -1))


@pytest.mark.parametrize("sampler", SAMPLERS)
@pytest.mark.parametrize("target", ["x0", "x_t", "mean"])
def test_guide_moves_coordinate_up(trained, sampler, target):
    diff, _ = trained
    k = 1
    calls = []

    def reward(x, ctx):
        calls.append((ctx.step, ctx.timestep, ctx.target, ctx.x0 is not None))
        return x[:, :, k].sum(dim=1)  # larger coordinate k = more reward

    base = diff.sample(8, H, sampler=sampler, generator=torch.Generator().manual_seed(0)).trajectory
    # x0 guidance moves the prediction itself; x_t guidance (Diffuser-style) is re-denoised by an x0 model at every
    # step, so its effect is much weaker per unit of scale
    scale, min_shift, ratio = {"x0": (0.1, 0.05, 5.0), "x_t": (1.0, 0.008, 1.5), "mean": (0.1, 0.05, 5.0)}[target]
    guided_out = diff.sample(8, H, sampler=sampler, generator=torch.Generator().manual_seed(0),
                             guide=Guidance(reward, scale=scale, target=target))
    guided = guided_out.trajectory
    shift = (guided - base).mean(dim=(0, 1))
    assert shift[k].item() > min_shift, shift
    others = torch.cat([shift[:k], shift[k + 1:]]).abs().max()
    assert shift[k].item() > ratio * others.item(), shift  # the other coordinates are not pushed the same way
    assert len(guided_out.guide_values) == 20 and guided_out.guide_values[0].shape == (8,)
    assert [c[0] for c in calls] == list(range(20)) and calls[0][1] == 19
    assert all(c[2] == target and c[3] == (target != "x_t") for c in calls)


def test_mean_guidance_is_the_posterior_mean_plus_the_step(trained):
    """target="mean" guides the reverse step's mean: x_{t-1} - mu is the sampler's noise alone (mean 0, the
    posterior variance), and the guide is called with mu, not with x0 or x_t."""
    diff, _ = trained
    seen = []

    def record(x, ctx):
        seen.append((ctx.step, x.detach().clone(), ctx.x0.clone(), ctx.x_t.clone()))
        return (x * 0.0).sum(dim=(1, 2))  # zero reward: the step is unguided, only mu is observed

    n = 4096
    out = diff.sample(n, H, generator=torch.Generator().manual_seed(0), return_trace=True,
                      guide=Guidance(record, scale=1.0, target="mean"))
    sched = diff.make_sampler("ddpm")
    for step in (2, 10, 18):
        _, mu, x0, x_t = seen[step]
        assert not torch.allclose(mu, x0) and not torch.allclose(mu, x_t)
        noise = out.trace[step + 1] - mu
        var = diff._posterior_variance(sched.timesteps, step, torch.float32)
        assert noise.mean().abs() < 4 * var ** 0.5 / (n * H * D) ** 0.5
        assert abs(noise.std().item() - var ** 0.5) < 0.03 * var ** 0.5
    _, mu, x0, _ = seen[-1]
    assert torch.allclose(mu, x0, atol=1e-6)  # the last step's mean is the clean prediction
    # deterministic samplers: the sample is the mean; DDIM with noise refuses
    for s in ("ddim", "dpmsolver++"):
        seen.clear()
        out = diff.sample(4, H, sampler=s, generator=torch.Generator().manual_seed(0), return_trace=True,
                          guide=Guidance(record, scale=1.0, target="mean"))
        assert all(torch.equal(mu, out.trace[i + 1]) for i, mu, _, _ in seen)
    with pytest.raises(ValueError, match="eta = 0"):
        diff.sample(2, H, sampler="ddim", eta=1.0, guide=Guidance(record, target="mean"))


def test_max_step_norm_caps_the_step_and_keeps_its_direction(trained):
    diff, _ = trained
    w = torch.tensor([1.0, -3.0, 0.0, 0.5])
    got = []

    def rew(x, ctx):
        got.append(x.detach().clone())
        return (x * w).sum(dim=(1, 2))  # gradient w everywhere: step direction w, norm scale * |w| * sqrt(H)

    diff = GaussianDiffusion(diff.model, DiffusionConfig(clip_sample=False))  # the data-range clip changes steps
    out = diff.sample(3, H, generator=torch.Generator().manual_seed(0), return_trace=True,
                      guide=Guidance(rew, scale=100.0, target="x0", max_step_norm=0.25))
    step = out.x0_trace - torch.stack(got)  # guided x0 minus the x0 the guide saw, per sampling step
    assert torch.allclose(step.flatten(2).norm(dim=2), torch.full((20, 3), 0.25), atol=1e-5)
    direction = step / step.flatten(2).norm(dim=2)[..., None, None]
    assert torch.allclose(direction, (w / (w.norm() * H ** 0.5)).expand_as(direction), atol=1e-5)
    with pytest.raises(ValueError, match="max_step_norm"):
        Guidance(rew, max_step_norm=0.0)
    with pytest.raises(ValueError, match="x0, x_t, mean"):
        Guidance(rew, target="eps")


def test_guide_options(trained):
    diff, _ = trained
    k = 2
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    rew = lambda x, ctx: x[:, :, k].sum(1)  # noqa: E731
    base = diff.sample(4, H, generator=gen()).trajectory
    # a bare callable with guide_scale
    a = diff.sample(4, H, generator=gen(), guide=rew, guide_scale=0.05).trajectory
    assert a[:, :, k].mean() > base[:, :, k].mean()
    # grad_mask limiting the guide to time step 3 only
    gm = torch.zeros(1, H, D)
    gm[:, 3] = 1
    b = diff.sample(4, H, generator=gen(), guide=Guidance(rew, scale=0.2, grad_mask=gm, scale_by_variance=True,
                                                          clip_grad_norm=1.0, clip_grad_value=0.5)).trajectory
    assert torch.isfinite(b).all()
    # stop_grad_timestep above every timestep = no guidance at all
    c = diff.sample(4, H, generator=gen(), guide=Guidance(rew, scale=1.0, stop_grad_timestep=99)).trajectory
    assert torch.equal(c, base)
    with pytest.raises(ValueError, match="reward of shape"):
        diff.sample(2, H, guide=lambda x, ctx: x.sum(-1))


def test_dual_phase_guide_sees_x0(trained):
    """A guide can switch energies on the predicted x0 (DexHandDiff's pre/post-contact phases)."""
    diff, _ = trained
    phases = []

    def two_phase(x0, ctx):
        near = (x0[:, -1, 0] > 0).float()  # "contact" decided per item from the prediction
        phases.append(near.clone())
        return near * x0[:, :, 1].sum(1) + (1 - near) * (-(x0[:, :, 0] ** 2).sum(1))

    out = diff.sample(6, H, generator=torch.Generator().manual_seed(0), guide=Guidance(two_phase, scale=0.02))
    assert torch.isfinite(out.trajectory).all() and len(phases) == 20


def test_cfg_weight_zero_and_one(trained_cfg):
    diff = trained_cfg
    cond = torch.tensor([[0.4, -0.4, 0.2, 0.0], [-0.3, 0.3, 0.0, 0.1]])
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    for s in SAMPLERS:
        uncond = diff.sample(2, H, sampler=s, generator=g()).trajectory  # cond=None: null condition
        masked = diff.sample(2, H, sampler=s, generator=g(), cond=cond,
                             cond_mask=torch.zeros(2, dtype=torch.bool)).trajectory
        condl = diff.sample(2, H, sampler=s, generator=g(), cond=cond).trajectory
        w0 = diff.sample(2, H, sampler=s, generator=g(), cond=cond, cfg_weight=0.0).trajectory
        w1 = diff.sample(2, H, sampler=s, generator=g(), cond=cond, cfg_weight=1.0).trajectory
        w2 = diff.sample(2, H, sampler=s, generator=g(), cond=cond, cfg_weight=2.0).trajectory
        assert torch.equal(w0, uncond) and torch.equal(masked, uncond)
        assert torch.equal(w1, condl)
        assert not torch.allclose(w2, condl) and not torch.allclose(condl, uncond)
    # the condition is used: conditional samples start nearer their offset than unconditional ones
    many = cond.repeat(8, 1)
    c = diff.sample(16, H, generator=g(), cond=many, cfg_weight=1.5).trajectory
    u = diff.sample(16, H, generator=g()).trajectory
    assert (c[:, 0] - many).abs().mean() < (u[:, 0] - many).abs().mean()


def test_cfg_combination_formula(trained_cfg):
    """out = uncond + w (cond - uncond) on the raw network output."""
    diff = trained_cfg
    x, t = torch.randn(3, H, D), torch.full((3,), 10)
    cond = torch.randn(3, D)
    with torch.no_grad():
        u = diff.model(x, t, cond=None)
        c = diff.model(x, t, cond=cond)
        w = diff.network(x, t, cond, cfg_weight=1.2)
    torch.testing.assert_close(w, u + 1.2 * (c - u), rtol=1e-5, atol=1e-6)
