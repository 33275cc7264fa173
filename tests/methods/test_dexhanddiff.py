"""DexHandDiff planner: joint S&A diffusion + dynamics model + composed guidance, its variants, checkpoints."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from methods.checkpoint import CheckpointMeta
from methods.dexhanddiff import VARIANTS, DexHandDiff, DexHandDiffConfig
from methods.registry import build_planner
from methods.training import TrainConfig
from tests import _dexhanddiff_toy as toy

TINY = dict(horizon=8, dim=8, dim_mults=(1, 2), dynamics_hidden=64, inv_dyn_hidden=64)


def _tc(steps):
    return TrainConfig(steps=steps, batch_size=32, log_every=50, checkpoint_every=10**6, progress=False,
                       ema_start_step=10**6)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny dexhanddiff trained 200 steps on the toy push data."""
    p, data = toy.problem(), toy.episodes()
    torch.manual_seed(0)
    cfg = DexHandDiffConfig(**TINY)
    planner = DexHandDiff(cfg, p)
    run = tmp_path_factory.mktemp("dhd")
    res = planner.fit(data, _tc(200), run, CheckpointMeta("dexhanddiff", cfg, data.dataset_id, data.dataset_hash))
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return planner, p, data, rows, res


def _clone(planner, p, **changes):
    q = DexHandDiff(dataclasses.replace(planner.config, **changes), p)
    q.load_state_dict(planner.state_dict())
    return q


def _contact_obs(data, n=8):
    ep = torch.as_tensor(data.observations[1])
    d = (ep[:, :2] - ep[:, 2:4]).norm(dim=-1)
    i = int(torch.nonzero(d < 0.08)[0])
    return ep[i : i + 1].repeat(n, 1), torch.as_tensor(data.observations[1][:1]).repeat(n, 1)


def test_trains_and_plans(trained):
    planner, p, data, rows, res = trained
    for r in rows:
        for k in ("loss", "diffusion_loss", "dynamics_loss", "consistency_loss"):
            assert torch.isfinite(torch.tensor(r[k])), (k, r)
    assert rows[-1]["dynamics_loss"] < 0.5 * rows[0]["dynamics_loss"]
    near, _ = _contact_obs(data, 3)
    goal = torch.full((3, 1), 0.7)
    plan = planner.plan(near, goal, generator=torch.Generator().manual_seed(0))
    assert plan.actions.shape == (3, 8, toy.A) and plan.states.shape == (3, 8, toy.S)
    assert torch.equal(plan.states[:, 0], near)
    assert torch.isfinite(plan.actions).all() and torch.isfinite(plan.states).all()
    assert plan.info["guide_values"].shape == (20, 3) and plan.info["phase_mask"].shape == (3,)
    assert set(plan.info["guide_terms"]) == {"align", "goal", "object_change", "dynamics"}
    # paper-size U-Net at door size: 3.97M parameters at transition dim 67 (= 39 + 28)
    from methods.backbone import TemporalUnet, count_parameters
    assert abs(count_parameters(TemporalUnet(67, 32, (1, 2, 4, 8))) - 3.97e6) < 0.01e6


def test_goal_guidance_moves_object_toward_goal(trained):
    planner, p, data, *_ = trained
    near, _ = _contact_obs(data)
    goal = torch.full((8, 1), 0.9)
    err = {}
    for name, guide in (("none", "none"), ("goal", "goal"), ("full", "interaction")):
        plan = _clone(planner, p, guide=guide).plan(near, goal, generator=torch.Generator().manual_seed(0))
        err[name] = (plan.states[:, 1:, 4] - 0.9).abs().mean().item()
    assert err["goal"] < err["none"] - 0.02, err
    assert err["full"] < err["none"], err


def test_direction_keeping_cap_and_mean_target(trained):
    """guide_max_norm (a cap on the step's norm, not on each entry) and Eq. 5 on the posterior mean both still
    guide toward the goal; bad values are refused."""
    planner, p, data, *_ = trained
    near, _ = _contact_obs(data)
    goal = torch.full((8, 1), 0.9)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    ref = _clone(planner, p, guide="none").plan(near, goal, generator=gen())
    none_err = (ref.states[:, 1:, 4] - 0.9).abs().mean().item()
    for kw in (dict(guide_max_step=None, guide_max_norm=0.5),
               dict(guide_target="mean", guide_max_step=None, guide_max_norm=0.5)):
        plan = _clone(planner, p, guide="goal", **kw).plan(near, goal, generator=gen())
        err = (plan.states[:, 1:, 4] - 0.9).abs().mean().item()
        assert err < none_err - 0.01, (kw, err, none_err)
    with pytest.raises(ValueError, match="guide_target"):
        DexHandDiffConfig(guide_target="eps")
    with pytest.raises(ValueError, match="guide_max_norm"):
        DexHandDiffConfig(guide_max_norm=0.0)


def test_align_guidance_moves_palm_to_contact(trained):
    planner, p, data, *_ = trained
    _, far = _contact_obs(data)
    goal = torch.full((8, 1), 0.9)
    dist = {}
    for name in ("none", "interaction"):
        plan = _clone(planner, p, guide=name).plan(far, goal, generator=torch.Generator().manual_seed(0))
        dist[name] = (plan.states[:, 1:, :2] - plan.states[:, 1:, 2:4]).norm(dim=-1).mean().item()
        if name == "interaction":
            assert (plan.info["phase_mask"] < 0.01).all()  # far from contact: hand phase
    assert dist["interaction"] < dist["none"] - 0.02, dist


def test_disc_holds_goal_dims(trained):
    planner, p, data, *_ = trained
    near, _ = _contact_obs(data, 4)
    goal = torch.tensor([[0.1], [0.3], [0.5], [0.7]])
    q = _clone(planner, p, guide="inpaint", dynamics_guide=False)
    plan = q.plan(near, goal, generator=torch.Generator().manual_seed(1))
    assert torch.equal(plan.states[:, -1, 4:5], goal)
    assert torch.equal(plan.states[:, 0], near)
    assert plan.info["guide_values"] is None


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_builds_and_plans(variant):
    p = toy.problem()
    torch.manual_seed(0)
    planner = build_planner(variant, p, **TINY)
    planner.fit_normalizers(toy.episodes(4))
    batch = next(iter([planner.training_data(toy.episodes(4))[torch.arange(6)]]))
    loss, logs = planner.loss(batch)
    assert torch.isfinite(loss)
    obs = torch.as_tensor(toy.episodes(2).observations[0][:2])
    plan = planner.plan(obs, torch.full((2, 1), 0.5), generator=torch.Generator().manual_seed(0), steps=4)
    assert plan.actions.shape == (2, 8, toy.A) and plan.states.shape == (2, 8, toy.S)
    assert torch.equal(plan.states[:, 0], obs)
    assert (planner.inv_dyn is None) == planner.config.joint


def test_checkpoint_round_trip_bit_identical(tmp_path):
    p, data = toy.problem(), toy.episodes(6)
    torch.manual_seed(0)
    cfg = DexHandDiffConfig(**TINY)
    a = DexHandDiff(cfg, p)
    meta = CheckpointMeta("dexhanddiff", cfg, data.dataset_id, data.dataset_hash)
    a.fit(data, _tc(20), tmp_path, meta)
    torch.manual_seed(123)
    b = DexHandDiff(cfg, p)
    assert b.load_trained(tmp_path, meta) == 20
    obs = torch.as_tensor(data.observations[0][:3])
    goal = torch.full((3, 1), 0.6)
    pa = a.plan(obs, goal, generator=torch.Generator().manual_seed(5))
    pb = b.plan(obs, goal, generator=torch.Generator().manual_seed(5))
    assert torch.equal(pa.actions, pb.actions) and torch.equal(pa.states, pb.states)


def test_user_guide_file_drives_planning(trained, tmp_path):
    planner, p, data, *_ = trained
    f = tmp_path / "guide.py"
    f.write_text(
        "import torch\n"
        "def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):\n"
        "    obs = self.unnormalize_obs(normed_obs)\n"
        "    target = kwargs['goal'][:, None, 0]\n"
        "    r = -torch.mean(torch.abs(obs[..., 4] - target), dim=1)\n"
        "    if 'goal' not in self.scaling_factors:\n"
        "        self.scaling_factors['goal'] = 30.0 / (r[0].abs().item() + 1e-6)\n"
        "    return r * self.scaling_factors['goal']\n"
    )
    near, _ = _contact_obs(data)
    goal = torch.full((8, 1), 0.9)
    base = _clone(planner, p, guide="none").plan(near, goal, generator=torch.Generator().manual_seed(0))
    q = _clone(planner, p, guide="none")
    plan = q.plan(near, goal, generator=torch.Generator().manual_seed(0), guide=f)
    assert plan.info["guide"].startswith("file:") and "goal" in plan.info["scaling_factors"]
    err = lambda pl: (pl.states[:, 1:, 4] - 0.9).abs().mean().item()  # noqa: E731
    assert err(plan) < err(base) - 0.02
    q2 = _clone(planner, p, guide_file=str(f))  # the config field does the same
    assert q2.plan(near, goal, generator=torch.Generator().manual_seed(0)).info["guide"].startswith("file:")


def test_state_only_variants_are_state_diffusion_planners():
    """joint=False builds a StateDexHandDiff: StateDiffusionPlanner's backbone (normalisers, training windows, state
    diffusion, inverse dynamics) plus the dynamics model, in the parameter order the saved optimiser states index,
    and the same checkpoint family as the joint model."""
    from methods.common import StateDiffusionPlanner
    from methods.dexhanddiff import StateDexHandDiff

    p = toy.problem()
    state = DexHandDiff(DexHandDiffConfig(**TINY, joint=False, guide="goal"), p)
    assert type(state) is StateDexHandDiff and isinstance(state, StateDiffusionPlanner)
    assert list(state._modules) == ["state_normalizer", "action_normalizer", "diffusion", "dynamics", "inv_dyn"]
    assert type(state).training_data is StateDiffusionPlanner.training_data
    assert type(state).method_id == "dexhanddiff" and type(state).Config is DexHandDiffConfig
    joint = DexHandDiff(DexHandDiffConfig(**TINY), p)
    assert type(joint) is DexHandDiff and list(joint._modules) == ["state_normalizer", "action_normalizer",
                                                                   "diffusion", "dynamics"]
    with pytest.raises(ValueError, match="joint=False"):
        StateDexHandDiff(DexHandDiffConfig(**TINY), p)


@pytest.mark.parametrize("joint", [True, False])
def test_the_composed_reward_is_stated_once(joint):
    """Guidance.fn (measuring) and Guidance.pure (once the factors are set) are one reward: same value and
    gradient, bit for bit."""
    from methods.backbone import GuideContext

    p = toy.problem()
    torch.manual_seed(0)
    planner = DexHandDiff(DexHandDiffConfig(**TINY, joint=joint, guide="goal"), p).eval()
    goal = torch.randn(3, p.goal_dim, generator=torch.Generator().manual_seed(1))
    x = torch.randn(3, 8, planner.transition_dim, generator=torch.Generator().manual_seed(2))
    guidance = planner.make_guidance(goal)
    ctx = GuideContext(step=0, num_steps=5, timestep=4, x_t=x, x0=x, target="x0")
    assert guidance.pure(x, ctx) is None  # the factors are measured by the first evaluation

    def value_and_grad(reward):
        xg = x.clone().requires_grad_()
        r = reward(xg)
        return r.detach(), torch.autograd.grad(r.sum(), xg)[0]

    first = value_and_grad(lambda xg: guidance.fn(xg, ctx))
    pure = guidance.pure(x, ctx)
    assert pure is not None
    for a, b in zip(value_and_grad(lambda xg: guidance.fn(xg, ctx)), value_and_grad(pure)):
        assert torch.equal(a, b)
    assert torch.equal(first[0], value_and_grad(pure)[0])
