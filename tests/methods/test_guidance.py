"""methods.guidance: energy terms, dual-phase composition, adaptive scales, guidance-file checker and loader."""
from __future__ import annotations

import pytest
import torch

from methods.dexhanddiff import DexHandDiff, DexHandDiffConfig
from methods.guidance import (
    ComposedGuide,
    GuideFileError,
    check_guidance_source,
    interaction_spec,
    load_guide_file,
    load_guide_source,
    phase_mask,
)
from methods.backbone import GuideContext
from tests import _dexhanddiff_toy as toy


def _planner(**kw):
    torch.manual_seed(0)
    pl = DexHandDiff(DexHandDiffConfig(horizon=8, dim=8, dim_mults=(1, 2), dynamics_hidden=32, **kw), toy.problem())
    pl.fit_normalizers(toy.episodes(4))
    return pl.eval()


def test_composed_gradient_reaches_states_and_actions():
    pl = _planner()
    # current state at contact: both phases' terms are active
    x = torch.randn(3, 8, toy.A + toy.S) * 0.3
    s0 = pl.state_normalizer.normalize(torch.tensor([[0.0, 0.5, 0.0, 0.5, 0.0]]))
    x[:, 0, toy.A:] = s0
    x.requires_grad_(True)
    fn = pl.make_guidance(torch.full((3, 1), 0.7)).fn
    r = fn(x, GuideContext(0, 20, 19, x.detach(), x.detach(), "x0"))
    assert r.shape == (3,) and torch.isfinite(r).all()
    (g,) = torch.autograd.grad(r.sum(), x)
    assert g[..., : toy.A].abs().sum() > 0  # actions (through the dynamics term)
    assert g[..., toy.A :].abs().sum() > 0  # states
    assert set(pl.composed.last_terms) == {"align", "goal", "object_change", "dynamics"}
    # adaptive scales: every term starts at its set magnitude (per item), cached until reset()
    for t in pl.composed.spec.terms:
        val = (pl.composed.scaling_factors[t.name] * pl.composed.last_terms[t.name]).abs()
        assert torch.allclose(val, torch.full_like(val, t.target), rtol=1e-4)
    first = {k: v.clone() for k, v in pl.composed.scaling_factors.items()}
    fn(x * 0.5, GuideContext(1, 20, 18, x.detach(), x.detach(), "x0"))
    assert all(torch.equal(first[k], pl.composed.scaling_factors[k]) for k in first)
    pl.reset()
    assert pl.composed.scaling_factors == {}


def test_phase_mask_switches_on_distance():
    p = toy.problem()
    states = torch.zeros(4, toy.S)
    states[:, 2:4] = torch.tensor([0.0, 0.5])
    states[:, 0:2] = torch.tensor([[0.0, 0.5 - d] for d in (0.5, 0.3, 0.02, 0.0)])
    m = phase_mask(p, states)
    assert m[0] < 1e-3 and m[1] < 1e-3 and m[2] > 0.95 and m[3] > 0.99
    assert torch.equal(phase_mask(toy.problem(in_hand=True), states), torch.ones(4))
    # in-hand spec: single phase, goal + fingers + dynamics + penalty, no alignment
    names = interaction_spec(toy.problem(in_hand=True)).names
    assert set(names) == {"goal", "object_change", "fingers", "dynamics"}


def test_gates_follow_the_mask():
    p = toy.problem()
    guide = ComposedGuide(interaction_spec(p, dynamics=False, adaptive=False), p)
    from methods.guidance import TrajectoryView
    s = torch.zeros(1, 8, toy.S, requires_grad=True)
    far = s + torch.tensor([0.0, -0.5, 0.0, 0.5, 0.0])
    view = TrajectoryView(p, far, None, far, None, torch.tensor([[0.8]]))
    (g,) = torch.autograd.grad(guide(view).sum(), s)
    assert g[..., 4].abs().max() < 1e-6 and g[..., :2].abs().sum() > 0  # only the hand moves before contact


# ---------------------------------------------------------------------------------------------------------------
# Guidance files
# ---------------------------------------------------------------------------------------------------------------
GOOD = """
import torch
import torch.nn.functional as F
import math

def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):
    obs = self.unnormalize_obs(normed_obs)
    r = -torch.mean(torch.abs(obs[..., 4] - kwargs['goal'][:, None, 0]), dim=1)
    for i in range(2):
        r = r - 0.01 * F.relu(normed_actions[:, i]).sum(-1)
    if dyn_model is not None:
        r = r - torch.mean(((dyn_model(normed_obs[:, :-1], normed_actions[:, :-1]) - normed_obs[:, 1:]) ** 2).sum(-1), dim=1)
    return r * math.sqrt(1.0)
"""


def test_valid_file_loads_and_validates(tmp_path):
    f = tmp_path / "ok.py"
    f.write_text(GOOD)
    assert check_guidance_source(GOOD) == []
    g = load_guide_file(f, toy.problem())
    assert g.validated_for == "toy_push"


@pytest.mark.parametrize("body,reason", [
    ("import os\nos.system('touch {marker}')\n", "import of 'os'"),
    ("open('{marker}', 'w').write('x')\n", "open"),
    ("X = (1).__class__\n", "__class__"),
    ("X = eval('1')\n", "eval"),
    ("def f():\n    while True:\n        pass\n", "while"),
    ("import torch\nX = torch.load\n", "'load'"),
    ("import torch\ntorch.save(torch.zeros(1), '{marker}')\n", "'save'"),
    ("import numpy as np\nX = np.load\n", "'load'"),
    ("from subprocess import run\n", "subprocess"),
    ("import torch\nX = torch.os\n", "'os'"),
    ("X = [c for c in ().__class__.__base__.__subclasses__()]\n", "__class__"),
    ("import torch\nX = getattr(torch, 'lo' + 'ad')\n", "getattr"),
    ("class A:\n    pass\n", "class"),
    ("def g():\n    global X\n", "global"),
])
def test_malicious_files_are_refused_before_running(tmp_path, body, reason):
    marker = tmp_path / "pwned"
    f = tmp_path / "bad.py"
    src = body.format(marker=marker) + GOOD
    f.write_text(src)
    with pytest.raises(GuideFileError) as e:
        load_guide_file(f, toy.problem())
    assert str(f) in str(e.value) and reason in str(e.value)
    assert e.value.line >= 1
    assert not marker.exists()


def test_runtime_proxy_blocks_modules_the_checker_cannot_see():
    g = load_guide_source(GOOD)
    import torch as real_torch
    proxy = g.fn.__globals__["torch"]
    with pytest.raises(AttributeError):
        proxy.__getattr__("os")
    assert proxy.nn.functional.relu is real_torch.nn.functional.relu
    with pytest.raises(ValueError):
        g.fn.__globals__["__builtins__"]["range"](10**9)


@pytest.mark.parametrize("ret,reason", [
    ("torch.zeros(3, 2, requires_grad=True).sum(-1, keepdim=True)", "shape"),
    ("torch.mean(normed_obs, dim=(1, 2)).detach()", "not differentiable"),
    ("torch.tensor([float(normed_obs.sum())] * normed_obs.shape[0])", "not differentiable"),
    ("torch.mean(normed_obs, dim=(1, 2)) / 0.0", "non-finite"),
    ("[1.0, 2.0, 3.0]", "torch.Tensor"),
])
def test_bad_outputs_are_rejected_at_validation(tmp_path, ret, reason):
    f = tmp_path / "g.py"
    f.write_text("import torch\n\ndef guidance_fn(self, normed_obs, normed_actions, dyn_model=None, "
                 f"without_normalizer=False, **kwargs):\n    return {ret}\n")
    assert check_guidance_source(f.read_text()) == []
    with pytest.raises(GuideFileError) as e:
        load_guide_file(f, toy.problem())
    assert reason in str(e.value) and str(f) in str(e.value)


def test_runtime_error_names_the_line(tmp_path):
    f = tmp_path / "g.py"
    f.write_text("import torch\n\ndef guidance_fn(self, normed_obs, normed_actions, dyn_model=None, "
                 "without_normalizer=False):\n    x = normed_obs[..., 999]\n    return x.sum(-1)\n")
    with pytest.raises(GuideFileError) as e:
        load_guide_file(f, toy.problem())
    assert e.value.line == 4 and "IndexError" in str(e.value)


def test_checker_reports_every_problem_with_lines():
    probs = check_guidance_source("import os\nimport sys\nx = 2 ** 10 ** 10\n")
    lines = [p.line for p in probs]
    assert 1 in lines and 2 in lines and 3 in lines
    assert any("guidance_fn" in p.reason for p in probs)
    assert check_guidance_source("def guidance_fn(self, a, b):\n  return (\n")[0].reason.startswith("syntax error")
