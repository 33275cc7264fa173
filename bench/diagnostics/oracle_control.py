"""The door oracle's positive control: can *any* controller stop the door at the goal from the oracle's trigger?

    python -m bench.diagnostics.oracle_control [--goals 40 60] [--seeds 10] [--margins 2 5 10 15 20 30]
        [--holds last freeze] [--gains 1 0.3 0.1] [--slow-from 30] [--leads 0 10 20] [--check-every 8]
        [--out FILE]

The model-side oracle pins every later plan's door state at the goal once the observed hinge passes a trigger
(``bench.diagnostics.guidance oracle``). Whether such pinning *can* succeed depends on the door, not on the model: the
demonstrations swing the door at hundreds of degrees per second, so a hand that stops late still carries the door
past the goal. This control runs the demonstrator itself (the DAPG expert, deterministic mean actions: the data's
policy) on held-out goals and tune seeds, and at the trigger (observed hinge >= goal - margin) switches to a
scripted hold for the rest of the episode:

* ``last``: repeat the last commanded action (the PD targets stay where they were);
* ``freeze``: command the hand's current joint positions (the PD targets jump to where the hand is).

A decelerating approach (``--gains`` below 1: within ``--slow-from`` degrees of the goal each action moves only
that fraction of the way from the previous action to the expert's) tests the other design, a hinge profile that
slows before the goal. It reports, per approach, margin and hold, the final hinge against the goal, how many doors end within the task's 10 degree
tolerance and how many meet the task's success rule (held within tolerance over the last 10 steps). A trigger
where a scripted hold succeeds in most episodes is a valid oracle trigger; one where it fails says the oracle, not
the model, could not succeed.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from bench.tasks.door import OBS_HINGE


def hold_action(env, mode: str, last: np.ndarray) -> np.ndarray:
    """The action of a scripted hold: `last` repeated, or the current joint positions as PD targets."""
    if mode == "last":
        return last
    u = env.unwrapped
    q = u.data.qpos[u.model.actuator_trnid[:, 0]]
    return np.clip((q - u.act_mean) / u.act_rng, -1.0, 1.0)


def rollout(task, policy, seed: int, margin_rad: float | None, mode: str, gain: float = 1.0,
            slow_rad: float = math.radians(30.0), lead_steps: float = 0.0, check_every: int = 1) -> dict:
    """One episode: the expert until the trigger (None: never), then the hold. With ``gain`` < 1 the approach
    decelerates: once the hinge is within ``slow_rad`` of the goal, each action moves only ``gain`` of the way from
    the previous one to the expert's (a low-pass filter that slows the hand and so the door it pushes). With
    ``lead_steps`` > 0 the trigger looks ahead: it compares hinge + lead_steps x (its change over the last step)
    with goal - margin, so a fast door triggers earlier than a slow one. ``check_every`` > 1 tests the trigger only
    every that many steps, with the hinge's rate over those steps, as a planner that replans that often sees it."""
    env = task.make_env()
    try:
        obs, info = env.reset(seed=seed)
        goal = info["goal"]
        hinges, obs_seq, trigger_step, trigger_hinge = [], [obs], None, None
        action = np.zeros(env.action_space.shape)
        prev_hinge = float(obs[OBS_HINGE])
        for t in range(task.max_episode_steps):
            if t % check_every == 0:
                rate = (obs[OBS_HINGE] - prev_hinge) / check_every
                prev_hinge = float(obs[OBS_HINGE])
                ahead = obs[OBS_HINGE] + lead_steps * rate
                if trigger_step is None and margin_rad is not None and ahead >= goal["angle"] - margin_rad:
                    trigger_step, trigger_hinge = t, float(obs[OBS_HINGE])
            if trigger_step is None:
                expert = np.clip(policy.mean_action(obs), -1.0, 1.0)
                slowing = gain < 1.0 and t > 0 and obs[OBS_HINGE] >= goal["angle"] - slow_rad
                action = action + gain * (expert - action) if slowing else expert
            else:
                action = hold_action(env, mode, action)
            obs, _, term, trunc, info = env.step(action)
            obs_seq.append(obs)
            hinges.append(float(obs[OBS_HINGE]))
            if term or trunc:
                break
        obs_arr = np.asarray(obs_seq)
        return {"seed": seed, "trigger_step": trigger_step,
                "trigger_hinge_deg": None if trigger_hinge is None else math.degrees(trigger_hinge),
                "final_hinge_deg": math.degrees(hinges[-1]),
                "max_hinge_deg": math.degrees(max(hinges)), "goal_deg": math.degrees(goal["angle"]),
                "success": bool(task.rule.evaluate(obs_arr, goal))}
    finally:
        env.close()


def control(goals_deg, seeds: int, margins_deg, holds, dapg_dir=None, log=print, gains=(1.0,),
            slow_deg: float = 30.0, leads=(0.0,), check_every: int = 1) -> dict:
    from bench.evaluation import episode_seed
    from bench.tasks import get_task
    from data_collection.dapg import load_policy

    policy = load_policy("door", dapg_dir)
    rows = []
    for g in goals_deg:
        task = get_task(f"door_open@{g:g}")
        settings = [(None, "none", 1.0, 0.0)] + [(m, h, k, ld) for ld in leads for k in gains for m in margins_deg
                                                 for h in holds]
        for margin, mode, gain, lead in settings:
            eps = [rollout(task, policy, episode_seed(0, i, "tune"), None if margin is None else math.radians(margin),
                           mode, gain, math.radians(slow_deg), lead, check_every) for i in range(seeds)]
            err = np.array([e["final_hinge_deg"] - g for e in eps])
            row = {"goal_deg": g, "margin_deg": margin, "hold": mode, "approach_gain": gain, "slow_from_deg": slow_deg,
                   "lead_steps": lead, "check_every": check_every, "episodes": eps,
                   "within_10deg": int(np.sum(np.abs(err) <= 10.0)), "success": int(sum(e["success"] for e in eps)),
                   "n": len(eps), "final_minus_goal_deg_median": float(np.median(err)),
                   "final_minus_goal_deg_p10_p90": [float(np.percentile(err, 10)), float(np.percentile(err, 90))]}
            rows.append(row)
            log(f"goal {g:g}  lead {lead:g}  gain {gain:.2f}  margin {margin if margin is not None else '-':>4}  "
                f"hold {mode:6s}: "
                f"within 10 deg {row['within_10deg']}/{row['n']}, success {row['success']}/{row['n']}, "
                f"final - goal median {row['final_minus_goal_deg_median']:+.1f} deg")
    return {"kind": "dexbench.oracle_control", "format_version": 1, "policy": {"sha256": policy.sha256},
            "split": "tune", "rows": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.diagnostics.oracle_control",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--goals", type=float, nargs="+", default=[40.0, 60.0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--margins", type=float, nargs="+", default=[2.0, 5.0, 10.0, 15.0, 20.0, 30.0])
    p.add_argument("--holds", nargs="+", default=["last", "freeze"], choices=["last", "freeze"])
    p.add_argument("--gains", type=float, nargs="+", default=[1.0],
                   help="approach gains (< 1: decelerate within --slow-from degrees of the goal)")
    p.add_argument("--slow-from", type=float, default=30.0)
    p.add_argument("--leads", type=float, nargs="+", default=[0.0],
                   help="look-ahead of the trigger in steps of the hinge's last change (0: the hinge itself)")
    p.add_argument("--check-every", type=int, default=1,
                   help="test the trigger every N steps only (a planner replanning every N steps sees that)")
    p.add_argument("--dapg-dir", default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    from methods.provenance import write_record

    rec = control(a.goals, a.seeds, a.margins, a.holds, a.dapg_dir, gains=a.gains, slow_deg=a.slow_from,
                  leads=a.leads, check_every=a.check_every)
    if a.out:
        write_record(rec, a.out, module="bench.diagnostics.oracle_control", argv=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
