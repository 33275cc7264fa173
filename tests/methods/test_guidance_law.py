"""The guidance-law options of DexHandDiff (issue 10): dynamics-consistent actions, consistent goal encodings,
adaptive factors measured on clean plans at contact, and shipped models."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from methods.backbone.hooks import Guidance, GuideContext
from methods.dexhanddiff import DexHandDiff, DexHandDiffConfig
from methods.dynamics import DynamicsModel, dynamics_consistent_actions
from methods.guidance.compose import ComposedGuide, goal_spec, interaction_spec
from methods.guidance.terms import TrajectoryView
from tests import _dexhanddiff_toy as push_toy
from tests import _door_toy as toy

TINY = dict(horizon=8, dim=8, dim_mults=(1, 2), dynamics_hidden=32)


def test_dynamics_consistent_actions_recover_the_actions_of_a_rollout():
    """States rolled out from known actions: starting from other actions, the refinement brings the learned
    model's one-step error down by orders of magnitude, keeps the bound and leaves the last action alone."""
    torch.manual_seed(0)
    dyn = DynamicsModel(4, 2, 32).eval()
    true_a = torch.rand(3, 6, 2) * 1.2 - 0.6
    s = [torch.randn(3, 4) * 0.3]
    with torch.no_grad():
        for t in range(5):
            s.append(dyn(s[-1], true_a[:, t]))
    states = torch.stack(s, 1)
    start = torch.zeros(3, 6, 2)
    start[:, -1] = 0.7

    def err(a):
        with torch.no_grad():
            return float(((dyn(states[:, :-1], a[:, :-1]) - states[:, 1:]) ** 2).sum())

    out = dynamics_consistent_actions(dyn, states, start, steps=300, lr=0.05, bound=1.0)
    assert err(out) < 1e-3 * err(start)
    assert out.abs().max() <= 1.0 and torch.equal(out[:, -1], start[:, -1])
    assert dynamics_consistent_actions(dyn, states, start, steps=0, lr=0.05) is start


def test_consistent_encodings_move_the_handle_and_flag_with_the_hinge():
    """The post-step of `consistent_encodings`: a guidance step on the hinge alone comes out with the handle
    position and the open flag of the new angle (the toy door's geometry); the hinge keeps its step."""
    p = toy.problem()
    pl = DexHandDiff(DexHandDiffConfig(**TINY, consistent_encodings=True), p)
    data = toy.episodes(n=8)
    pl.fit_normalizers(data)
    post = pl._encoding_step()
    theta = torch.linspace(0.2, 0.9, 8)
    states = torch.as_tensor(toy.state(np.tile(theta.numpy()[None], (2, 1))), dtype=torch.float32)
    x_old = torch.cat([torch.zeros(2, 8, 1), pl.state_normalizer.normalize(states)], -1)
    moved = states.clone()
    moved[:, 1:, 0] += 0.4  # crosses the flag's 1.0 rad for the later steps
    x_new = x_old.clone()
    x_new[..., 1:2] = pl.state_normalizer.normalize(moved)[..., :1]
    out = pl.state_normalizer.unnormalize(post(x_old, x_new)[..., 1:])
    want = torch.as_tensor(toy.state(moved[..., 0].numpy().astype(np.float64)), dtype=torch.float32)
    torch.testing.assert_close(out, want, atol=1e-5, rtol=0)
    assert DexHandDiff(DexHandDiffConfig(**TINY), push_toy.problem())._encoding_step() is None


def _view(p, states):
    return TrajectoryView(problem=p, states=states, actions=None, states_n=states, actions_n=None,
                          goal=torch.full((states.shape[0], 1), 0.5))


def test_clean_measurement_waits_for_the_last_step_and_for_contact():
    """factor_measure "clean": no factor is fixed on an intermediate denoising step; on a clean plan the
    contact-gated goal term is measured only for the items at contact (mask > 0.5), the ungated align term for all."""
    p = push_toy.problem()
    guide = ComposedGuide(interaction_spec(p, dynamics=False, measure="clean"), p)
    states = torch.zeros(2, 5, push_toy.S)
    states[:, :, 4] = 0.1
    states[0, :, 0:2], states[0, :, 2:4] = 0.0, 0.01  # item 0: palm at the contact point
    states[1, :, 0:2], states[1, :, 2:4] = 0.0, 0.8  # item 1: far from it
    guide.measuring = False
    guide(_view(p, states))
    assert all(torch.isnan(f).all() for f in guide.scaling_factors.values())
    guide.measuring = True
    guide(_view(p, states))
    f = guide.scaling_factors
    assert torch.isfinite(f["align"]).all()
    assert torch.isfinite(f["goal"][0]) and torch.isnan(f["goal"][1])
    first = ComposedGuide(goal_spec(), p)  # the paper's listings: the first evaluation fixes them
    first(_view(p, states))
    assert torch.isfinite(first.scaling_factors["goal"]).all()
    with pytest.raises(ValueError, match="measure"):
        goal_spec(measure="sometime")


def test_post_step_runs_after_every_guide_step():
    seen = []

    def post(old, new):
        seen.append(float((new - old).abs().max()))
        return new * 0 + 7.0

    g = Guidance(fn=lambda x, ctx: -(x ** 2).sum(dim=(1, 2)), scale=0.1, n_steps=3, post_step=post)
    x, _ = g.step(torch.ones(2, 3, 4), GuideContext(0, 1, 0, torch.zeros(2, 3, 4), None, "x0"), None, 1.0)
    assert len(seen) == 3 and torch.all(x == 7.0)


def test_new_guidance_fields_are_sampling_settings_and_checked():
    c = DexHandDiffConfig()
    for f in ("action_projection_steps", "action_projection_lr", "factor_measure", "consistent_encodings"):
        assert f in DexHandDiffConfig.SAMPLING_FIELDS
    assert c.training_identity() == dataclasses.replace(
        c, action_projection_steps=50, consistent_encodings=True).training_identity()
    with pytest.raises(ValueError, match="factor_measure"):
        DexHandDiffConfig(factor_measure="later")
    with pytest.raises(ValueError, match="action_projection_steps"):
        DexHandDiffConfig(action_projection_steps=-1)


def test_toy_door_data_only_opens_to_ninety():
    data = toy.episodes(n=16)
    finals = np.degrees([o[-1, 0] for o in data.observations])
    assert np.all(np.abs(finals - 90) < 8), finals
    s = toy.state(np.array([0.3]))
    assert np.allclose(toy.step(s, np.array([[1.0]]))[0, 0], 0.4) and math.isclose(s[0, 1], 0.5 * math.cos(0.3))


def test_object_change_penalty_leaves_the_task_band_free():
    """delta None: changes within the task's per-dim band (problem.extras["object_free_change"]) cost nothing,
    faster ones cost their excess; delta 0 (the legacy setting) is an L1 penalty on every change."""
    from methods.guidance.terms import ObjectChangeTerm

    p = toy.problem()  # band 0.1 rad per step on the hinge
    states = torch.zeros(1, 4, toy.S)
    states[0, :, 0] = torch.tensor([0.0, 0.05, 0.1, 0.3])  # steps of 0.05, 0.05, 0.2
    band = ObjectChangeTerm(delta=None).reward(_view(p, states))
    l1 = ObjectChangeTerm(delta=0.0).reward(_view(p, states))
    torch.testing.assert_close(band, torch.tensor([-(0.2 - 0.1) / 3]), atol=1e-4, rtol=0)
    torch.testing.assert_close(l1, torch.tensor([-0.3 / 3]), atol=1e-4, rtol=0)
