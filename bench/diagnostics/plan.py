"""What DexHandDiff's guidance does to one plan, measured on the trained cpu-preset door model without the simulator.

16 states from the training data (door at 12-28 degrees, palm within 6 cm of the handle: the phase where the goal
decides how far to open) are planned from for held-out goals 40 and 80 degrees, under sampling settings given as
NAME=FIELD=VALUE[;FIELD=VALUE...]. Per setting and goal it records the plan's median hinge after the first chunk
(8 steps, what gets executed) and at its end, how far the planned actions moved from the unguided plan (mean
|delta| in normalised units), the plan's dynamics error under the learned model (mean over transitions of
|s_{t+1} - T(s_t, a_t)|^2, normalised), and per guidance term the mean gradient magnitude on the action and hinge
entries, with the share of entries whose step hit the per-entry cap.

Usage (from the repository root):
  .venv/bin/python -m bench.diagnostics.plan [--train-steps N] [NAME=SETTINGS ...] \
      > results/cpu/guidance_check/plan_diag.json
`--train-steps N`: the same model trained to N steps (bench.run --train-steps), for the training-budget question.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np
import torch

from bench.evaluation.cell import prepare
from bench.run import parse_overrides
from bench.tasks.door import OBS_HINGE
from methods.accel import accelerate
from methods.provenance import write_record

DEFAULT = ["default=", "none=guide=none", "norm05=guide_max_step=null;guide_max_norm=0.5",
           "mean_norm05=guide_target=mean;guide_max_step=null;guide_max_norm=0.5",
           "mean_norm2=guide_target=mean;guide_max_step=null;guide_max_norm=2"]


def start_states(data, n=16, seed=0):
    obs = np.concatenate([np.asarray(o) for o in data.observations[:300]])
    off = np.linalg.norm(obs[:, 35:38], axis=1)
    idx = np.where((obs[:, OBS_HINGE] > 0.2) & (obs[:, OBS_HINGE] < 0.5) & (off < 0.06))[0]
    return torch.tensor(obs[np.random.default_rng(seed).choice(idx, n, replace=False)], dtype=torch.float32)


def main(specs):
    from bench.presets import get_preset

    torch.set_num_threads(1)
    preset = get_preset("cpu")
    if specs[:1] == ["--train-steps"]:
        preset = preset.with_train_steps(int(specs[1]))
        specs = specs[2:] or DEFAULT
    prep = prepare("dexhanddiff", "door_open@40", preset, data_source="dapg", train=False)
    prep.ensure_trained()
    # the recording below wraps the eager guide, so every guidance call must run it (the default graph backend would
    # take over once an episode's scaling factors are measured)
    pl = accelerate(prep.planner.eval(), guide="eager")
    s0 = start_states(prep.data)
    base_cfg, a_dim = pl.config, pl.action_dim
    hinge_entry = a_dim + OBS_HINGE
    grads: list[dict] = []
    build = pl._composed_reward

    def recording(goal):  # per-term gradients of each guidance call, as the composed guide weighs them
        fn, pure = build(goal)

        def wrapped(x, ctx):
            view = pl._view(x, goal)
            m = pl.composed.mask(view)
            terms = {}
            for term in pl.composed.spec.terms:
                r = term.reward(view)
                c = pl.composed._factor(term.name, r)
                phased = pl.composed.spec.phased  # as ComposedGuide gates its terms (goal-only guides are not)
                gate = 1.0 if not phased or term.phase == "always" else (m if term.phase == "contact" else 1 - m)
                (g,) = torch.autograd.grad((gate * term.weight * c * r).sum(), x, retain_graph=True,
                                           allow_unused=True)
                terms[term.name] = torch.zeros_like(x) if g is None else g.detach()
            grads.append(terms)
            return fn(x, ctx)

        return wrapped, pure

    pl._composed_reward = recording

    def plan(sets, goal_deg):
        over = parse_overrides(sets, "dexhanddiff", "door_open@40")
        pl.config = dataclasses.replace(base_cfg, **over)
        pl.composed = pl._build_composed()
        pl.reset()
        grads.clear()
        goal = torch.full((len(s0), 1), math.radians(goal_deg))
        p = pl.plan(s0, goal, generator=torch.Generator().manual_seed(1), horizon=32)
        return p, list(grads)

    def dyn_error(p):
        sn, an = pl.state_normalizer.normalize(p.states), pl.action_normalizer.normalize(p.actions)
        b, h, s = sn.shape
        with torch.no_grad():
            pred = pl.dynamics(sn[:, :-1].reshape(-1, s), an[:, :-1].reshape(-1, a_dim)).reshape(b, h - 1, s)
        return float(((pred - sn[:, 1:]) ** 2).sum(-1).mean())

    ref, _ = plan(["guide=none"], 40)
    ref_a = pl.action_normalizer.normalize(ref.actions)
    out = {"model": prep.model_key, "train_steps": preset.train.steps, "start_hinge_deg": [round(math.degrees(v)) for v in s0[:, OBS_HINGE].tolist()],
           "settings": {}}
    for spec in specs:
        name, _, sets = spec.partition("=")
        sets = [s for s in sets.split(";") if s]
        rows = {}
        for goal_deg in (40, 80):
            p, g = plan(sets, goal_deg)
            row = {
                "hinge_after_chunk_deg": round(math.degrees(float(p.states[:, 8, OBS_HINGE].median())), 1),
                "hinge_plan_end_deg": round(math.degrees(float(p.states[:, -1, OBS_HINGE].median())), 1),
                "action_change": round(float((pl.action_normalizer.normalize(p.actions) - ref_a).abs().mean()), 4),
                "dynamics_error": round(dyn_error(p), 4),
            }
            if g:
                alpha = float(pl.problem.guidance_scale if pl.config.guidance_scale is None
                              else pl.config.guidance_scale)
                cap = pl.config.guide_max_step
                total = [sum(t.values()) for t in g]
                row["grad_mean_abs"] = {k: {"actions": float(np.mean([t[k][..., :a_dim].abs().mean() for t in g])),
                                            "hinge": float(np.mean([t[k][..., hinge_entry].abs().mean() for t in g]))}
                                        for k in g[0]}
                if cap:
                    hit = [(t.abs() * alpha > cap).float() for t in total]
                    row["share_at_cap"] = {"actions": round(float(np.mean([h[..., :a_dim].mean() for h in hit])), 3),
                                           "all": round(float(np.mean([h.mean() for h in hit])), 3)}
            rows[f"goal_{goal_deg}"] = row
        out["settings"][name] = {"set": sets, **rows}
        print(f"{name}: {json.dumps(rows)}", file=sys.stderr, flush=True)
    write_record(out, None, module="bench.diagnostics.plan", argv=specs)


if __name__ == "__main__":
    main(sys.argv[1:] or DEFAULT)
