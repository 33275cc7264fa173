"""Diagnostics of DexHandDiff's goal adaptation on the door, on a trained model and held-out goals only.

    python -m bench.diagnostics.guidance jacobian [--preset cpu] [--out FILE]
    python -m bench.diagnostics.guidance oracle --mode MODE [--lead 20 --margin 5] [--goals 40 80] [--out FILE]
    python -m bench.diagnostics.guidance sweep NAME=FIELD=VALUE[;FIELD=VALUE...] ... [--out-dir DIR]
    python -m bench.diagnostics.guidance dynamics [--out FILE]

``jacobian`` (no simulator): from 16 training states with the door at 12-28 degrees and the palm at the handle,
an unguided sampling run is recorded; at several denoising steps the sample x_t is perturbed along a direction in
normalised units and the rest of the run is repeated with the same noise. It reports how much the first 8 planned
actions (what gets executed) change per unit of perturbation, for the network's own x0 prediction at that step
and for the final plan. Directions: the hinge entries of every planned step after the first (``hinge``); the hinge
with every other door-angle encoding moved consistently by the door's geometry (``encodings``: handle position,
palm - handle, open flag; `bench.tasks.door.angle_encodings`); the mean state change per unit of hinge change in
the demonstrations while the hand holds the handle (``data_tangent``: arm and fingers too); and, as a reference,
the same-size move of the hand-joint entries alone (``hand``). Near-zero responses to the door directions mean
that no guidance on the door state can change what is executed.

``oracle`` (closed loop, bench.evaluation on the tune split): the door oracle of ``bench.diagnostics.door_oracle``
(``--mode none|actions|hinge|ramp|ramp_door|encodings|freeze``, ``--lead``, ``--margin``, ``--replan-every``).

``dynamics`` (simulator): does the learned dynamics model know what an action change does? From 200 demonstration
states with the palm at the handle and the door at 6-60 degrees, the simulator is stepped once with the data's action
and once with that action moved by 0.3 normalised units along a random direction; the model's predicted change of
the next state (normalised) is compared with the simulator's (ratio of norms, cosine), for the whole state and for
the hinge.

``sweep`` (closed loop): each named setting of sampling fields evaluated on the held-out goals (tune split), one
record per setting and goal (``<out-dir>/<name>_a<goal>.json``, skipped when present): success, ghost L2, the final
hinge of every episode and, from the episodes' goal traces, the median hinge the plans promised at their end while
the door was open but short of the goal (does the plan follow the goal?).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from bench.diagnostics.door_oracle import FIELDS, oracle
from bench.tasks.door import OBS_HINGE


TRAIN_STEPS: int | None = None  # --train-steps: the preset's model trained further (bench.run --train-steps)


def _load(preset: str, data_source: str, task: str = "door_open@40", overrides=None):
    from bench.evaluation.cell import prepare
    from bench.presets import get_preset

    preset = get_preset(preset) if TRAIN_STEPS is None else get_preset(preset).with_train_steps(TRAIN_STEPS)
    prep = prepare("dexhanddiff", task, preset, data_source=data_source, train=False, lazy_data=False,
                   planner_overrides=overrides)
    prep.ensure_trained()
    return prep


def start_states(data, n=16, seed=0) -> torch.Tensor:
    """Training states with the door at 12-28 degrees and the palm within 6 cm of the handle."""
    obs = np.concatenate([np.asarray(o) for o in data.observations[:300]])
    off = np.linalg.norm(obs[:, slice(*FIELDS["palm_minus_handle"])], axis=1)
    idx = np.where((obs[:, OBS_HINGE] > 0.2) & (obs[:, OBS_HINGE] < 0.5) & (off < 0.06))[0]
    return torch.tensor(obs[np.random.default_rng(seed).choice(idx, n, replace=False)], dtype=torch.float32)


def data_tangent(data, n_episodes=1000) -> np.ndarray:
    """Mean state change per radian of hinge change over demonstration steps with the palm at the handle and the
    door moving (least squares through the origin)."""
    ds, dh = [], []
    for o in data.observations[:n_episodes]:
        o = np.asarray(o, dtype=np.float64)
        d = np.diff(o, axis=0)
        held = np.linalg.norm(o[:-1, slice(*FIELDS["palm_minus_handle"])], axis=1) < 0.06
        moving = np.abs(d[:, OBS_HINGE]) > 1e-3
        keep = held & moving
        ds.append(d[keep])
        dh.append(d[keep, OBS_HINGE])
    ds, dh = np.concatenate(ds), np.concatenate(dh)
    return (ds * dh[:, None]).sum(0) / (dh * dh).sum()


def _directions(pl, s0, data) -> dict[str, torch.Tensor]:
    """Unit directions (1 normalised hinge unit) in state space, (S,) or (B, S), normalised coordinates."""
    from bench.tasks.door import angle_encodings

    sn = pl.state_normalizer
    eps = 1e-3
    unit = sn.unnormalize(torch.zeros(1, pl.state_dim))
    dphys = (sn.unnormalize(torch.full((1, pl.state_dim), eps)) - unit)[0] / eps  # d phys / d norm, per dim
    hinge_per_unit = float(dphys[OBS_HINGE])
    out = {}
    v = torch.zeros(pl.state_dim)
    v[OBS_HINGE] = 1.0
    out["hinge"] = v
    moved = s0.clone().double()
    moved[:, OBS_HINGE] += hinge_per_unit * eps
    d_enc = (angle_encodings(moved, s0.double()) - angle_encodings(s0.double(), s0.double())) / eps
    enc = torch.zeros_like(s0)
    enc[:, OBS_HINGE] = 1.0
    for name, (a, b) in FIELDS.items():
        if name in ("handle", "palm_minus_handle", "open_flag"):
            enc[:, a:b] = (d_enc[:, a:b] * hinge_per_unit / dphys[a:b].double()).float()
    out["encodings"] = enc
    tan = torch.as_tensor(data_tangent(data), dtype=torch.float32) * hinge_per_unit / dphys
    out["data_tangent"] = tan
    hand = torch.zeros(pl.state_dim)
    a, b = FIELDS["hand_joints"]
    hand[a:b] = tan[a:b] / tan[a:b].norm().clamp_min(1e-9)
    out["hand"] = hand  # unit norm, for scale
    return out


@torch.no_grad()
def jacobian(prep, steps=None, eps=0.05, n_exec=8) -> dict:
    from methods.backbone.hooks import make_inpaint

    pl = prep.planner.eval()
    diff = pl.diffusion
    s0 = start_states(prep.data)
    b, h = s0.shape[0], pl.config.horizon
    a_dim = pl.action_dim
    shape = (b, h, pl.transition_dim)
    inp = make_inpaint({0: (pl.state_slice, pl.state_normalizer.normalize(s0))}, shape, "cpu")
    dirs = _directions(pl, s0, prep.data)

    def run_from(i0, x, gen_state):
        """Continue a DDPM run from step i0 with sample x and the generator in `gen_state`; returns
        (x0 prediction at step i0, final plan)."""
        sched = diff.make_sampler("ddpm")
        gen = torch.Generator().manual_seed(0)
        gen.set_state(gen_state)
        first = None
        for i, t in enumerate(sched.timesteps):
            if i < i0:
                continue
            t_int = int(t)
            out = diff.network(x, torch.full((b,), t_int, dtype=torch.long))
            x0 = inp.apply(diff.to_x0(out, x, torch.full((b,), t_int)).clamp(-1, 1))
            if first is None:
                first = x0
            x = inp.apply(sched.step(x0, t_int, x, generator=gen).prev_sample)
        return first, x

    # the reference run, remembering x_t and the generator state before every step
    sched = diff.make_sampler("ddpm")
    gen = torch.Generator().manual_seed(1)
    x = inp.apply(torch.randn(shape, generator=gen))
    xs, states = [], []
    for t in sched.timesteps:
        xs.append(x.clone())
        states.append(gen.get_state())
        t_int = int(t)
        out = diff.network(x, torch.full((b,), t_int, dtype=torch.long))
        x0 = inp.apply(diff.to_x0(out, x, torch.full((b,), t_int)).clamp(-1, 1))
        x = inp.apply(sched.step(x0, t_int, x, generator=gen).prev_sample)
    rows = {}
    n = len(sched.timesteps)
    for i in sorted(set(steps or (0, n // 4, n // 2, (3 * n) // 4, n - 1))):
        x0_ref, fin_ref = run_from(i, xs[i], states[i])
        assert torch.allclose(fin_ref, x, atol=1e-5), "replay of the reference run diverged"
        row = {"timestep": int(sched.timesteps[i])}
        for name, v in dirs.items():
            pert = torch.zeros(shape)
            pert[:, 1:, pl.state_slice] = v.reshape(-1, 1, pl.state_dim) if v.ndim == 2 else v
            x0_p, fin_p = run_from(i, xs[i] + eps * pert, states[i])
            da_x0 = (x0_p - x0_ref)[:, :n_exec, :a_dim].abs().mean() / eps
            da_fin = (fin_p - fin_ref)[:, :n_exec, :a_dim].abs().mean() / eps
            dh_fin = (fin_p - fin_ref)[:, 1:, a_dim + OBS_HINGE].mean() / eps
            row[name] = {"actions_x0": round(float(da_x0), 5), "actions_final": round(float(da_fin), 5),
                         "hinge_final": round(float(dh_fin), 4),
                         "perturbation_norm_per_step": round(float(v.norm(dim=-1).mean()), 3)}
        rows[f"step_{i}"] = row
        print(f"step {i} (t={row['timestep']}): " + ", ".join(
            f"{k} {row[k]['actions_x0']:.4f}/{row[k]['actions_final']:.4f}" for k in dirs), file=sys.stderr)
    tan = data_tangent(prep.data)
    return {"what": "mean |d action| of the first 8 planned actions per normalised unit along each direction "
                    "(actions_x0: the network's x0 at that step; actions_final: the finished plan), "
                    "and the mean change of the final plan's hinge (normalised) per unit",
            "eps": eps, "n_states": b, "start_hinge_deg": [round(math.degrees(v)) for v in s0[:, OBS_HINGE].tolist()],
            "data_tangent_top": {LAYOUT_NAME(i): round(float(tan[i]), 4) for i in np.argsort(-np.abs(tan))[:12]},
            "steps": rows}


def LAYOUT_NAME(i: int) -> str:  # noqa: N802 - a lookup, named like the constant it reads
    """The narrowest named door field of state index i, e.g. 'fingers[3]'."""
    best = min(((b - a, n, a) for n, (a, b) in FIELDS.items() if a <= i < b), default=None)
    return f"{best[1]}[{i - best[2]}]" if best else str(i)


@torch.no_grad()
def dynamics_check(prep, n=200, delta=0.3, seed=0) -> dict:
    from bench.tasks import get_task
    from data_collection.adroit import load_adroit_dataset

    pl = prep.planner.eval()
    ds = load_adroit_dataset("door", source="dapg")
    rng = np.random.default_rng(seed)
    env = get_task("door_open90").make_env()
    u = env.unwrapped
    env.reset(seed=0)
    sn, an = pl.state_normalizer, pl.action_normalizer
    rows = []
    for i in rng.permutation(ds.total_episodes)[:2 * n]:
        ep = ds[int(i)]
        obs = np.asarray(ep.observations)
        ok = np.where((obs[:-1, OBS_HINGE] > 0.1) & (obs[:-1, OBS_HINGE] < 1.05)
                      & (np.linalg.norm(obs[:-1, slice(*FIELDS["palm_minus_handle"])], axis=1) < 0.06))[0]
        if not len(ok):
            continue
        t = int(rng.choice(ok))
        state = {k: np.asarray(v[t], dtype=np.float64) for k, v in ep.infos["state"].items()}
        a = torch.as_tensor(ep.actions[t], dtype=torch.float32)[None]
        direction = torch.as_tensor(rng.normal(size=a.shape[1]), dtype=torch.float32)
        a2n = (an.normalize(a) + delta * direction / direction.norm()).clamp(-1, 1)
        a2 = an.unnormalize(a2n)
        nxt = []
        for act in (a, a2):
            u.set_env_state(state)
            o, *_ = env.step(act[0].numpy().astype(np.float64))
            nxt.append(torch.as_tensor(o, dtype=torch.float32)[None])
        s0 = sn.normalize(torch.as_tensor(obs[t], dtype=torch.float32)[None])
        sim = sn.normalize(nxt[1]) - sn.normalize(nxt[0])
        model = pl.dynamics(s0, a2n) - pl.dynamics(s0, an.normalize(a))
        h = OBS_HINGE
        rows.append((float(model.norm() / sim.norm().clamp_min(1e-9)),
                     float(torch.nn.functional.cosine_similarity(model, sim).item()),
                     float(model[0, h]), float(sim[0, h]),
                     float(((pl.dynamics(s0, an.normalize(a)) - sn.normalize(nxt[0])) ** 2).sum())))
        if len(rows) == n:
            break
    env.close()
    r = np.array(rows)
    hinge_corr = float(np.corrcoef(r[:, 2], r[:, 3])[0, 1])
    return {"what": "change of the next state (normalised) when the action moves by `delta` normalised units "
                    "along a random direction: learned dynamics model vs simulator, over `n` demonstration states",
            "n": len(rows), "delta": delta,
            "norm_ratio_model_over_sim": {"median": round(float(np.median(r[:, 0])), 3),
                                          "p10": round(float(np.percentile(r[:, 0], 10)), 3),
                                          "p90": round(float(np.percentile(r[:, 0], 90)), 3)},
            "cosine_median": round(float(np.median(r[:, 1])), 3),
            "hinge_change_correlation": round(hinge_corr, 3),
            "hinge_change_abs_median": {"model": round(float(np.median(np.abs(r[:, 2]))), 5),
                                        "sim": round(float(np.median(np.abs(r[:, 3]))), 5)},
            "one_step_error_data_action_median": round(float(np.median(r[:, 4])), 4)}


def _promised_end_deg(episodes, goal_rad) -> float | None:
    ends = [row[3] for e in episodes for row in (e["goal_trace"] or []) if 0.2 < row[1] < goal_rad - 0.05]
    return round(math.degrees(float(np.median(ends))), 1) if ends else None


def sweep(preset: str, data_source: str, specs: list[str], goals, tries: int, seeds: int, out_dir: Path) -> dict:
    from bench.data import state_scale
    from bench.evaluation import evaluate
    from bench.run import parse_overrides
    from bench.tasks import get_task

    out_dir.mkdir(parents=True, exist_ok=True)
    table = {}
    for spec in specs:
        name, _, sets = spec.partition("=")
        sets = [x for x in sets.split(";") if x]
        over = parse_overrides(sets, "dexhanddiff", "door_open@40") if sets else None
        for g in goals:
            f = out_dir / f"{name}_a{g}.json"
            if f.is_file():
                rec = json.loads(f.read_text())
            else:
                prep = _load(preset, data_source, f"door_open@{g}", over)
                cfg = prep.eval_config(tries=tries, seeds=seeds, split="tune", timing_episodes=0, progress=False)
                res = evaluate(prep.planner, get_task(f"door_open@{g}"), cfg, scale=state_scale(prep.data),
                               method_id="dexhanddiff")
                finals = [math.degrees(e["final_goal_quantity"][0]) for e in res.records]
                rec = {"setting": name, "set": sets, "goal_deg": g, "tries": tries, "seeds": seeds,
                       "success": res.summary["success_mean"], "success_per_try": res.summary["success_per_try"],
                       "ghost_l2": res.summary["ghost_l2"], "plan_ms_mean": res.summary["plan_ms_mean"],
                       "final_hinge_deg_median": round(float(np.median(finals)), 1),
                       "final_hinge_deg": [round(x, 1) for x in finals],
                       "plan_end_deg_median_below_goal": _promised_end_deg(res.records, math.radians(g)),
                       "model": prep.model_key, "loaded_step": prep.train_info.get("loaded_step"),
                       "episodes": [{k: e[k] for k in ("seed", "try", "success", "final_goal_quantity",
                                                       "ghost_l2", "min_contact_distance", "goal_trace")}
                                    for e in res.records]}
                f.write_text(json.dumps(rec, indent=1) + "\n")
            table[f"{name}@{g}"] = {k: rec[k] for k in ("success", "final_hinge_deg_median", "ghost_l2",
                                                         "plan_end_deg_median_below_goal")}
            print(f"{name:>14} open {g}: success {rec['success']:.2f}, final hinge {rec['final_hinge_deg_median']}, "
                  f"plan end {rec['plan_end_deg_median_below_goal']}, ghost {rec['ghost_l2']:.2f}", file=sys.stderr,
                  flush=True)
    return table


def main(argv=None) -> int:
    from methods.provenance import write_record

    p = argparse.ArgumentParser(prog="python -m bench.diagnostics.guidance")
    p.add_argument("what", choices=["jacobian", "oracle", "sweep", "dynamics"])
    p.add_argument("specs", nargs="*", help="sweep: NAME=FIELD=VALUE[;FIELD=VALUE...] (JSON values)")
    p.add_argument("--out-dir", default="results/cpu/guidance_law", help="sweep: one record per setting and goal")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--data-source", default="dapg")
    p.add_argument("--mode", default="hinge", choices=["hinge", "ramp", "ramp_door", "encodings", "freeze", "actions",
                                                   "none"])
    p.add_argument("--margin", type=float, default=2.0, help="oracle: trigger at goal - MARGIN degrees")
    p.add_argument("--lead", type=float, default=0.0, help="oracle: the trigger looks LEAD steps ahead at the "
                                                            "hinge's rate (bench.diagnostics.oracle_control)")
    p.add_argument("--replan-every", type=int, default=None, help="oracle: replan every N steps (the trigger is "
                                                                   "tested at each plan)")
    p.add_argument("--goals", type=float, nargs="+", default=[40, 80])
    p.add_argument("--tries", type=int, default=2)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="sampling settings")
    p.add_argument("--out", default=None)
    p.add_argument("--train-steps", type=int, default=None, help="the preset's model trained to N steps")
    a = p.parse_args(argv)
    global TRAIN_STEPS
    TRAIN_STEPS = a.train_steps
    torch.set_num_threads(1)
    from bench.run import parse_overrides

    over = parse_overrides(a.set, "dexhanddiff", "door_open@40") if a.set else None
    goals = [g if g % 1 else int(g) for g in a.goals]
    if a.what == "sweep":
        rec = {"table": sweep(a.preset, a.data_source, a.specs, goals, a.tries, a.seeds, Path(a.out_dir))}
    elif a.what == "dynamics":
        rec = dynamics_check(_load(a.preset, a.data_source))
        print(json.dumps(rec), file=sys.stderr)
    elif a.what == "jacobian":
        rec = jacobian(_load(a.preset, a.data_source, overrides=over))
    else:
        rec = oracle(lambda task: _load(a.preset, a.data_source, task, over), a.mode, goals, a.tries, a.seeds,
                     a.margin, a.lead, a.replan_every)
    rec.update(preset=a.preset, settings=a.set)
    write_record(rec, a.out, module="bench.diagnostics.guidance", argv=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
