"""The door oracle's plan wrapper (bench.diagnostics.door_oracle.OracleInpaint) on a real smoke DexHandDiff model:
the trigger (margin, look-ahead on the hinge's rate, latched per episode) and what each mode pins."""
from __future__ import annotations

import math

import pytest
import torch

from tests.bench.test_run import data_root  # noqa: F401 - the 4-episode door set fixture


@pytest.fixture(scope="module")
def planner(data_root, tmp_path_factory):
    from bench.evaluation.cell import prepare

    prep = prepare("dexhanddiff", "door_open30", "smoke", data_source="dapg", data_root=data_root,
                   ckpt_dir=tmp_path_factory.mktemp("ckpt"))
    return prep.planner.eval()


def _obs(hinges_deg):
    from bench.tasks.door import OBS_HINGE

    obs = torch.zeros(len(hinges_deg), 39)
    obs[:, OBS_HINGE] = torch.tensor([math.radians(h) for h in hinges_deg])
    return obs


def _plan(wrapped, hinges_deg, goal_deg=30.0, seed=0):
    goal = torch.full((len(hinges_deg), 1), math.radians(goal_deg))
    return wrapped.plan(_obs(hinges_deg), goal, generator=torch.Generator().manual_seed(seed))


def test_actions_mode_holds_the_last_executed_action_after_the_trigger(planner):
    from bench.diagnostics.door_oracle import OracleInpaint

    w = OracleInpaint(planner, "actions", margin_deg=2.0, replan_every=1)
    w.reset()
    first = _plan(w, [0.0, 29.0])  # episode 1 is past goal - margin, but no action has been executed yet
    second = _plan(w, [0.0, 29.0], seed=1)
    w.unwrap()
    held = first.actions[1, 0]
    assert torch.allclose(second.actions[1], held.expand_as(second.actions[1]), atol=1e-5)
    assert not torch.allclose(second.actions[0], first.actions[0, 0].expand_as(second.actions[0]), atol=1e-3)
    assert w.trigger_plans == [None, 0] and w.trigger_hinge_deg == [None, 29.0]
    w = OracleInpaint(planner, "actions", margin_deg=2.0, replan_every=1)
    for hinges in ([0.0, 29.0], [29.0, 0.0]):  # two batches (tries): the records of both are kept
        w.reset()
        _plan(w, hinges)
    w.unwrap()
    assert w.trigger_plans == [None, 0, 0, None]


def test_the_trigger_looks_ahead_and_stays_fired(planner):
    from bench.diagnostics.door_oracle import OracleInpaint
    from bench.tasks.door import OBS_HINGE

    wrappers = []
    for lead in (0.0, 2.0):
        w = OracleInpaint(planner, "hinge", margin_deg=2.0, lead_steps=lead, replan_every=1)
        w.reset()
        _plan(w, [10.0])
        out = _plan(w, [20.0])  # 10 degrees a step: two steps ahead is 40 >= 28
        _plan(w, [15.0])  # the door swung back below the trigger: a fired trigger stays fired
        w.unwrap()
        wrappers.append(w)
    plain, ahead = wrappers
    assert plain.trigger_plans == [None] and ahead.trigger_plans == [1]
    pinned = out.states[0, 1:, OBS_HINGE]
    assert torch.allclose(pinned, torch.full_like(pinned, math.radians(30.0)), atol=1e-4)
    ahead = OracleInpaint(planner, "hinge", margin_deg=2.0, lead_steps=2.0, replan_every=1)
    ahead.reset()
    _plan(ahead, [0.0])
    ahead.unwrap()
    assert ahead.trigger_plans == [None]


def test_ramp_mode_keeps_the_doors_speed_until_the_goal_then_holds(planner):
    from bench.diagnostics.door_oracle import OracleInpaint
    from bench.tasks.door import OBS_HINGE

    w = OracleInpaint(planner, "ramp", margin_deg=2.0, lead_steps=2.0, replan_every=1)
    w.reset()
    _plan(w, [16.0, 0.0])
    out = _plan(w, [22.0, 0.0])  # episode 0: 6 degrees a step, 22 + 2 x 6 >= 28 fires; episode 1 never fires
    w.unwrap()
    assert w.trigger_plans == [1, None]
    [(moving, planned, acted)] = w.dynamics_rows  # the fired episode's plan only
    assert moving and math.isfinite(acted)
    assert planned == pytest.approx(min(30.0, 22.0 + 6.0 * 7) - 22.0, abs=1e-3)  # its first 8 transitions
    expect = [min(30.0, 22.0 + 6.0 * k) for k in range(1, out.states.shape[1])]
    got = [math.degrees(float(v)) for v in out.states[0, 1:, OBS_HINGE]]
    assert got == pytest.approx(expect, abs=1e-3)


def test_ramp_door_mode_pins_a_consistent_door(planner):
    from bench.diagnostics.door_oracle import FIELDS, OracleInpaint
    from bench.tasks.door import OBS_HINGE, angle_encodings

    w = OracleInpaint(planner, "ramp_door", margin_deg=2.0, lead_steps=2.0, replan_every=1)
    w.reset()
    _plan(w, [16.0])
    out = _plan(w, [22.0])
    w.unwrap()
    states = out.states[:, 1:]
    expect = [min(30.0, 22.0 + 6.0 * k) for k in range(1, out.states.shape[1])]
    assert [math.degrees(float(v)) for v in states[0, :, OBS_HINGE]] == pytest.approx(expect, abs=1e-3)
    assert torch.allclose(states[..., FIELDS["latch"][0]], torch.zeros(1), atol=1e-4)  # held at the observed 0
    derived = angle_encodings(states, _obs([22.0]))
    h0, h1 = FIELDS["handle"]
    assert torch.allclose(states[..., h0:h1], derived[..., h0:h1], atol=1e-4)
    assert torch.allclose(states[..., FIELDS["open_flag"][0]], torch.full((1,), -1.0), atol=1e-4)
