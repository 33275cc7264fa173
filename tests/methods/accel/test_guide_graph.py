"""methods.accel.guide_graph: the composed guide's reward and gradient as a captured graph, bitwise the eager plans."""
from __future__ import annotations

import copy
import pickle
import warnings

import pytest
import torch

from bench.perf.efficiency import build_timing_planner
from bench.presets import get_preset
from bench.perf.profile_methods import reset_state
from bench.tasks import get_task
from methods.accel import accelerate, guide_graph, guide_graphs
from methods.accel.guide_graph import GuideGraphs, _eval_batch_norm_backward


def _plans(planner, task, backend, *, seeds=(0,), steps=5, sampler="ddpm", batch=1):
    """Plans of one episode (reset once, two plan calls: the first measures the scaling factors eagerly)."""
    obs, goal = reset_state(task)
    o = torch.as_tensor(obs[None], dtype=torch.float32).repeat(batch, 1)
    g = torch.as_tensor(goal[None], dtype=torch.float32).repeat(batch, 1)
    accelerate(planner, guide=backend)
    planner.reset()
    out = []
    for seed in seeds:
        gen = torch.Generator().manual_seed(seed)
        out.append(planner.plan(o, g, history=o[:, None], sampler=sampler, steps=steps, generator=gen, horizon=8))
    return out


def _assert_same(a, b):
    assert torch.equal(a.actions, b.actions) and torch.equal(a.states, b.states)
    for key in ("guide_values", "phase_mask"):
        if a.info.get(key) is not None:
            assert torch.equal(a.info[key], b.info[key]), key
    assert a.info.get("guide_terms", {}).keys() == b.info.get("guide_terms", {}).keys()
    for k, v in a.info.get("guide_terms", {}).items():
        assert torch.equal(v, b.info["guide_terms"][k]), k
    for k, v in a.info.get("scaling_factors", {}).items():
        assert torch.equal(v, b.info["scaling_factors"][k]), k


CASES = [("dexhanddiff", "door_open30"), ("dexhanddiff", "pen_full"), ("dexhanddiff", "hammer_full"),
         ("dexhanddiff", "relocate_half"), ("dexhanddiff", "block_half"), ("dyn_guide", "door_open30"),
         ("naive_guide", "relocate_full"), ("joint_sa", "hammer_half"), ("dyn_joint", "pen_half")]


@pytest.mark.parametrize("method,task_id", CASES)
def test_graph_guide_plans_are_bitwise_the_eager_plans(method, task_id):
    task = get_task(task_id)
    planner = build_timing_planner(method, task, get_preset("smoke"), "cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a capture that fails would warn and run eagerly
        graph = _plans(planner, task, "graph", seeds=(0, 1))
    assert len(guide_graphs(planner)) == 1, "the second plan of the episode runs the captured graph"
    eager = _plans(planner, task, "eager", seeds=(0, 1))
    for a, b in zip(eager, graph):
        _assert_same(a, b)


def test_graph_guide_batched_and_dpmsolver_and_new_weights():
    task = get_task("door_open90")
    planner = build_timing_planner("dexhanddiff", task, get_preset("smoke"), "cpu")
    kw = dict(seeds=(3, 4), sampler="dpmsolver++", steps=3, batch=3)
    for a, b in zip(_plans(planner, task, "eager", **kw), _plans(planner, task, "graph", **kw)):
        _assert_same(a, b)
    n = len(guide_graphs(planner))
    with torch.no_grad():  # the graph holds the dynamics weights: an in-place update must capture anew
        planner.dynamics.net[0].weight.mul_(1.5)
    new_graph = _plans(planner, task, "graph", **kw)
    assert len(guide_graphs(planner)) == n + 1
    for a, b in zip(_plans(planner, task, "eager", **kw), new_graph):
        _assert_same(a, b)
    planner.composed.spec.terms[0].weight = 2.0  # a changed guide setting too
    changed = _plans(planner, task, "graph", **kw)
    assert len(guide_graphs(planner)) == n + 2
    for a, b in zip(_plans(planner, task, "eager", **kw), changed):
        _assert_same(a, b)


def test_diffuser_guided_sampling_graph_is_bitwise_eager():
    task = get_task("relocate_half")
    planner = build_timing_planner("diffuser", task, get_preset("smoke"), "cpu", goal_mode="guide")
    obs, goal = reset_state(task)
    o, g = (torch.as_tensor(v[None], dtype=torch.float32) for v in (obs, goal))
    plans = {}
    for backend in ("eager", "graph"):
        accelerate(planner, guide=backend)
        plans[backend] = planner.plan(o, g, history=o[:, None], steps=5, generator=torch.Generator().manual_seed(2),
                                      horizon=8)
    assert len(guide_graphs(planner)) == 1
    assert torch.equal(plans["eager"].actions, plans["graph"].actions)
    assert torch.equal(plans["eager"].states, plans["graph"].states)


def test_user_guides_and_unguided_variants_never_capture():
    task = get_task("door_open30")
    planner = build_timing_planner("noguide", task, get_preset("smoke"), "cpu")
    _plans(planner, task, "graph")
    assert len(guide_graphs(planner)) == 0
    planner = build_timing_planner("dexhanddiff", task, get_preset("smoke"), "cpu")
    guidance = planner.make_guidance(torch.zeros(1, planner.problem.goal_dim))
    assert guidance.pure is not None and guidance.value_and_grad is None, "the planner states its reward once"
    wrap = planner.diffusion.__dict__["_guide_wrapper"]
    assert wrap(guidance).value_and_grad is not None, "the speed layer adds the captured route"
    accelerate(planner, guide="eager")
    assert planner.diffusion.__dict__["_guide_wrapper"] is None


def test_copies_carry_no_graphs_and_plan_alike():
    """(The planner itself does not pickle: its problem holds local functions.)"""
    task = get_task("pen_full")
    planner = build_timing_planner("dexhanddiff", task, get_preset("smoke"), "cpu")
    ref = _plans(planner, task, "graph", seeds=(0, 1))
    assert len(guide_graphs(planner)) == 1
    other = copy.deepcopy(planner)
    assert len(guide_graphs(other)) == 0
    for a, b in zip(ref, _plans(other, task, "graph", seeds=(0, 1))):
        _assert_same(a, b)
    graphs = pickle.loads(pickle.dumps(guide_graphs(planner)))
    assert len(graphs) == 0 and graphs.name == guide_graphs(planner).name


def test_value_dependent_python_is_refused_once_and_runs_eagerly():
    graphs = GuideGraphs(name="test")
    x = torch.randn(2, 4, 3)

    def branchy(x):
        r = (x ** 2).sum(dim=(1, 2))
        return (r * 2 if bool(r.sum() > 0) else r,)

    with pytest.warns(RuntimeWarning, match="capturing the guide failed"):
        assert graphs(branchy, x, (), state_key=0) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert graphs(branchy, x, (), state_key=0) is None  # remembered: no second capture, no second warning
    assert len(graphs) == 0

    def smooth(x, w):
        return ((x * w).tanh().sum(dim=(1, 2)), x.mean())

    w = torch.randn(3)
    out = graphs(smooth, x, (w,), state_key=1)
    want = guide_graph.eager_value_and_grad(smooth, x, (w,))
    assert len(out) == 3 and all(torch.equal(a, b) for a, b in zip(out, want))
    assert graphs(smooth, x.to(torch.float64), (w.double(),), state_key=1) is not None and len(graphs) == 2


@pytest.mark.parametrize("rows", [1, 7, 31, 310])
def test_eval_batch_norm_backward_matches_the_cpu_kernel_bitwise(rows):
    torch.manual_seed(rows)
    c = 64
    g, x, w = torch.randn(rows, c), torch.randn(rows, c), torch.randn(c)
    mean, var = torch.randn(c), torch.rand(c) + 0.05
    want = torch.ops.aten.native_batch_norm_backward(g, x, w, mean, var, torch.empty(0), torch.empty(0), False,
                                                     1e-5, [True, False, False])[0]
    got = _eval_batch_norm_backward(g, x, w, mean, var, None, None, False, 1e-5, [True, False, False])[0]
    assert torch.equal(got, want)
    with pytest.raises(NotImplementedError):
        _eval_batch_norm_backward(g, x, w, mean, var, None, None, True, 1e-5, [True, False, False])


def test_backend_names_are_checked():
    with pytest.raises(ValueError, match="valid: graph, eager"):
        guide_graph.check_backend("fast")
    assert guide_graph.default_backend() == guide_graph.check_backend(None) == "graph"
