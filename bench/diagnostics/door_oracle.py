"""The door oracle of DexHandDiff's goal adaptation: a closed-loop evaluation in which, once a door's trigger fires,
every later plan gets extra inpainted entries, so a plan is told where the door should be (or what the hand should
do) and the simulator says whether the executed door follows.

The trigger fires when the observed hinge + ``lead`` x its rate per step >= goal - ``margin`` degrees, and stays
fired (``bench.diagnostics.oracle_control`` is its positive control: which triggers let a scripted hold stop the
expert's door at all). The modes (``OracleInpaint``):

* ``none``: nothing pinned, only the trigger recorded: the same evaluation's baseline;
* ``actions``: every planned action at the last executed one: the scripted hold through the planner, the
  instrument's own check (it validates the trigger and the closed loop, not the inpainting of states);
* ``hinge``: the hinge of every planned step after the first at the goal (a jump when the trigger fires early);
* ``ramp``: that hinge at min(goal, hinge + k x its observed rate) for planned step k: the door keeps its speed
  until the goal, then holds;
* ``ramp_door``: the ramp for the door's geometry: latch held, handle position and open flag derived from the
  ramped hinge (``bench.tasks.door.angle_encodings``);
* ``encodings`` / ``freeze``: the hinge at the goal with the other door encodings / the whole state held at the
  observation.

Per plan after the trigger it also records the hinge rise the plan's states promise over their first 8 transitions
against the rise its actions give under the model's learned dynamics, for the plans made while the door moved:
whether the planned actions follow the planned door. Run through ``python -m bench.diagnostics.guidance oracle``.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Callable

import numpy as np
import torch

from bench.tasks.door import LAYOUT, OBS_HINGE, angle_encodings

FIELDS = {n: (a, b) for n, a, b in LAYOUT.fields}


class OracleInpaint:
    """Wraps a DexHandDiff planner: once a door's trigger fires, its plans get extra inpainted entries.

    The trigger fires when hinge + ``lead_steps`` x (the hinge's rate per step since the last plan) >= goal -
    ``margin_deg`` and stays fired for the rest of the episode. ``bench.diagnostics.oracle_control`` tests, with the
    demonstrator and a scripted hold, which triggers can stop the door at all. Modes: ``hinge`` pins the hinge of
    every planned step after the first at the goal; ``encodings`` also the other door-angle encodings at their
    observed values; ``freeze`` the whole state at the observation but its hinge at the goal; ``actions`` every
    planned action at the last executed one (the scripted hold itself, through the planner: the instrument's
    positive control); ``ramp`` pins the hinge of planned step k at min(goal, hinge + k x its observed rate per
    step), so the plan keeps the door's speed until it reaches the goal and then holds it there (a brake in the
    plan, with no jump); ``ramp_door`` the same ramp for the door's geometry: the latch held at its observed angle
    and the handle position and open flag re-derived from the ramped hinge (``angle_encodings``); ``none`` pins
    nothing and only records when the trigger fires (the same evaluation's baseline). With a look-ahead trigger the
    door may still be far from the goal when it fires (``trigger_hinge_deg``): the ``hinge`` pin then is a jump,
    not a hold."""

    def __init__(self, planner, mode: str, margin_deg: float = 2.0, lead_steps: float = 0.0, replan_every: int = 8):
        self.pl, self.mode = planner, mode
        self.tol, self.lead, self.every = math.radians(margin_deg), lead_steps, replan_every
        self._sample = planner.diffusion.sample
        self._obs = self._goal = self._prev_hinge = self._fired = self._last_action = self._rate = None
        self.trigger_plans: list[int | None] = []  # per episode, over every batch: the plan the trigger fired at
        self.trigger_hinge_deg: list[float | None] = []  # and the observed hinge then
        # per plan after the trigger, over its first 8 transitions, degrees: the hinge rise the plan's states promise
        # and the rise its actions give under the learned dynamics (the sum of T(s_k, a_k)'s hinge increments over
        # the planned s_k), and whether the observed door was moving then (>= 0.5 degrees per step)
        self.dynamics_rows: list[tuple[bool, float, float]] = []
        self._start = 0
        self._plans = 0
        planner.diffusion.sample = self._wrapped_sample

    def unwrap(self):
        """Give the planner its own sampler back."""
        self.pl.diffusion.sample = self._sample

    def reset(self):
        self._prev_hinge = self._fired = self._last_action = self._rate = None
        self._plans = 0
        return self.pl.reset()

    def _fire(self) -> torch.Tensor:
        hinge = self._obs[:, OBS_HINGE]
        rate = torch.zeros_like(hinge) if self._prev_hinge is None else (hinge - self._prev_hinge) / self.every
        self._prev_hinge, self._rate = hinge.clone(), rate
        fired = hinge + self.lead * rate >= self._goal[:, 0] - self.tol
        if self._fired is None:  # the first plan of a batch
            self._fired = torch.zeros_like(fired)
            self._start = len(self.trigger_plans)
            self.trigger_plans += [None] * len(fired)
            self.trigger_hinge_deg += [None] * len(fired)
        for b in torch.nonzero(fired & ~self._fired).flatten().tolist():
            self.trigger_plans[self._start + b] = self._plans
            self.trigger_hinge_deg[self._start + b] = round(math.degrees(float(hinge[b])), 1)
        self._fired |= fired
        return self._fired

    def _wrapped_sample(self, batch_size, horizon, *, inpaint=None, **kw):
        from methods.backbone.hooks import Inpaint, make_inpaint

        pl = self.pl
        shape = (batch_size, horizon, pl.transition_dim)
        device = next(pl.parameters()).device
        base = make_inpaint(inpaint, shape, device)
        mask = base.mask.expand(shape).clone()
        values = base.values.expand(shape).clone()
        fired = self._fire()
        if self.mode == "none":
            pass
        elif fired.any() and self.mode == "actions":
            if self._last_action is not None:
                an = pl.action_normalizer.normalize(self._last_action.to(device))
                for b in torch.nonzero(fired).flatten().tolist():
                    mask[b, :, : pl.action_dim] = True
                    values[b, :, : pl.action_dim] = an[b]
        elif fired.any():
            target, dims = self._pinned_states(horizon)
            tn = pl.state_normalizer.normalize(target.to(device))
            cols = [pl.state_slice.start + d for d in dims]
            for b in torch.nonzero(fired).flatten().tolist():
                mask[b, 1:, cols] = True
                values[b, 1:, cols] = tn[b, 1:][:, dims]
        return self._sample(batch_size, horizon, inpaint=Inpaint(mask, values), **kw)

    def _pinned_states(self, horizon: int) -> tuple[torch.Tensor, list[int]]:
        """The planned states this mode pins (B, horizon, S), physical units, and which state dims it pins."""
        def dims_of(*names):
            return [d for n in names for d in range(*FIELDS[n])]

        target = self._obs[:, None].repeat(1, horizon, 1)
        if self.mode in ("ramp", "ramp_door"):
            steps = torch.arange(horizon, dtype=torch.float32)[None]
            ramp = self._obs[:, OBS_HINGE, None] + steps * self._rate.clamp(min=0)[:, None]
            hinge = torch.minimum(self._goal[:, :1], ramp)
            target[..., OBS_HINGE] = torch.maximum(hinge, self._obs[:, OBS_HINGE, None])  # never below the door
            if self.mode == "ramp":
                return target, [OBS_HINGE]
            return angle_encodings(target, self._obs), dims_of("latch", "hinge", "handle", "open_flag")
        target[..., OBS_HINGE] = self._goal[:, :1]
        if self.mode == "hinge":
            return target, [OBS_HINGE]
        if self.mode == "encodings":
            return target, [OBS_HINGE] + dims_of("latch", "handle", "palm_minus_handle", "open_flag")
        return target, list(range(self.pl.state_dim))  # freeze

    def plan(self, obs, goal, **kw):
        self._obs, self._goal = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(goal, dtype=torch.float32)
        out = self.pl.plan(obs, goal, **kw)
        self._plans += 1
        n_exec = min(self.every, out.actions.shape[1])
        self._last_action = out.actions[:, n_exec - 1].detach().to("cpu", torch.float32)
        if getattr(self.pl, "dynamics", None) is not None and self._fired is not None and self._fired.any():
            planned, acted = self._rises(out.states, out.actions)
            moving = self._rate >= math.radians(0.5)
            self.dynamics_rows += [(bool(moving[b]), round(float(planned[b]), 3), round(float(acted[b]), 3))
                                   for b in torch.nonzero(self._fired).flatten().tolist()]
        return out

    @torch.no_grad()
    def _rises(self, states, actions, n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
        """Per plan, degrees over its first `n` transitions: the planned hinge rise, and the rise of the learned
        dynamics' one-step hinge predictions from the planned states and actions."""
        pl = self.pl
        sn = pl.state_normalizer.normalize(states[:, : n + 1].float())
        an = pl.action_normalizer.normalize(actions[:, :n].float())
        b, h, d = sn.shape
        pred = pl.dynamics(sn[:, :-1].reshape(-1, d), an[:, : h - 1].reshape(-1, an.shape[-1])).reshape(b, h - 1, d)
        pred_hinge = pl.state_normalizer.unnormalize(pred)[..., OBS_HINGE]
        hinge = states[:, :h, OBS_HINGE].float()
        return torch.rad2deg(hinge[:, -1] - hinge[:, 0]), torch.rad2deg((pred_hinge - hinge[:, :-1]).sum(1))

    def __getattr__(self, name):
        return getattr(self.pl, name)


def _spread(v: list) -> dict | None:
    """Mean, quartiles and count of a list of numbers (None when empty)."""
    if not v:
        return None
    q = np.percentile(v, [25, 50, 75])
    return {"mean": round(float(np.mean(v)), 3), "q25": round(float(q[0]), 3), "median": round(float(q[1]), 3),
            "q75": round(float(q[2]), 3), "n": len(v)}


def _rises_summary(rows: list) -> dict:
    """`OracleInpaint.dynamics_rows` summarised for the plans made while the door moved and for all of them: the
    planned hinge rise over the first 8 transitions, the learned dynamics' rise from the planned actions, and
    their difference (> 0: the actions would open the door further than the plan's states say)."""
    out = {}
    for name, keep in (("door_moving", lambda r: r[0]), ("all", lambda r: True)):
        sel = [r for r in rows if keep(r)]
        out[name] = {"planned": _spread([r[1] for r in sel]), "dynamics": _spread([r[2] for r in sel]),
                     "dynamics_minus_planned": _spread([r[2] - r[1] for r in sel])}
    return out


def reached_summary(episodes, goal_deg: float, tol_deg: float = 2.0) -> dict:
    """Of the episodes whose door reached the goal (the oracle's trigger), how many and where they ended."""
    reach = math.radians(goal_deg - tol_deg)
    hit = [e for e in episodes if e["goal_trace"] and max(r[1] for r in e["goal_trace"]) >= reach]
    finals = sorted(round(math.degrees(e["final_goal_quantity"][0]), 1) for e in hit)
    return {"reached_goal": len(hit), "of": len(episodes), "final_hinge_deg_of_reached": finals,
            "stopped_within_10deg": sum(abs(f - goal_deg) <= 10 for f in finals)}


def oracle(load: Callable, mode: str, goals, tries: int, seeds: int, margin_deg: float = 2.0,
           lead_steps: float = 0.0, replan_every: int | None = None) -> dict:
    """The oracle of ``mode`` on each held-out goal (tune split, ``tries`` x ``seeds``). ``load(task_id)`` gives the
    trained DexHandDiff model's ``Prepared`` for a door task (``bench.diagnostics.guidance`` passes one)."""
    from bench.data import state_scale
    from bench.evaluation import evaluate
    from bench.tasks import get_task

    out = {"mode": mode, "margin_deg": margin_deg, "lead_steps": lead_steps, "goals": {}}
    for g in goals:
        prep = load(f"door_open@{g}")
        pl = prep.planner.eval()
        extra = {} if replan_every is None else {"replan_every": replan_every}
        cfg = prep.eval_config(tries=tries, seeds=seeds, split="tune", timing_episodes=0, progress=False, **extra)
        out["replan_every"] = cfg.replan_every
        out["loaded_step"] = prep.train_info.get("loaded_step")
        wrapped = OracleInpaint(pl, mode, margin_deg, lead_steps, cfg.replan_every)
        t0 = time.perf_counter()
        res = evaluate(wrapped, get_task(f"door_open@{g}"), cfg, scale=state_scale(prep.data), method_id="oracle")
        eps = res.records
        finals = [math.degrees(e["final_goal_quantity"][0]) for e in eps]
        out["goals"][str(g)] = {"success": res.summary["success_mean"], "ghost_l2": res.summary["ghost_l2"],
                                "final_hinge_deg_median": round(float(np.median(finals)), 1),
                                "final_hinge_deg": [round(f, 1) for f in finals],
                                **reached_summary(eps, g),
                                "triggered": sum(t is not None for t in wrapped.trigger_plans),
                                "trigger_hinge_deg": wrapped.trigger_hinge_deg,
                                "wall_s": round(time.perf_counter() - t0, 1),
                                "dynamics_rises_deg": _rises_summary(wrapped.dynamics_rows),
                                "episodes": [{k: e[k] for k in ("seed", "success", "final_goal_quantity",
                                                                "goal_trace")} for e in eps]}
        print(f"oracle {mode} open {g}: success {res.summary['success_mean']:.2f}, median final hinge "
              f"{np.median(finals):.1f}, ghost {res.summary['ghost_l2']:.2f}", file=sys.stderr)
    return out


__all__ = ["FIELDS", "OracleInpaint", "oracle", "reached_summary"]
