"""How often the door demonstrations themselves end at each table goal: the success a perfect imitation would get.

The expert set is open-90 only. For each goal angle this counts the episodes whose last `hold_steps` hinge angles
are all within the task's tolerance of the goal (the door tasks' own success rule, HoldAtEnd(HingeNear), read off
the stored observations), and the longest stretch each episode spends within tolerance. `reach_windows` asks what
goal inpainting at the end of a plan conditions on: of the training windows (train horizon 32) that start with the
door shut and the palm away from the handle, how many end with the door within tolerance of 90 degrees. Usage:
  .venv/bin/python -m bench.diagnostics.door_prior [MAX_EPISODES] > results/cpu/guidance_check/data_prior.json
"""
from __future__ import annotations

import math
import sys

import numpy as np

from bench.data import training_episodes
from methods.provenance import write_record
from bench.tasks import get_task
from bench.tasks.door import OBS_HINGE, PAPER_ANGLES


def longest_run(flags: np.ndarray) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def main(max_episodes=None):
    task = get_task("door_open90")
    rule = task.rule
    tol, hold = rule.predicate.angle_tol, rule.hold_steps
    data = training_episodes(task, source="dapg", max_episodes=max_episodes)
    hinges = [np.asarray(o)[:, OBS_HINGE] for o in data.observations]
    out = {"dataset": data.dataset_id, "dataset_hash": data.dataset_hash, "episodes": len(hinges),
           "angle_tol_deg": math.degrees(tol), "hold_steps": hold, "goals": {}}
    for ang in PAPER_ANGLES:
        near = [np.abs(h - math.radians(ang)) <= tol for h in hinges]
        runs = np.array([longest_run(n) for n in near])
        out["goals"][f"open{ang}"] = {
            "share_ending_at_goal": float(np.mean([n[-hold:].all() for n in near])),
            "longest_stay_steps_median": float(np.median(runs)), "longest_stay_steps_max": int(runs.max())}
    horizon, far, shut = 32, 0.10, 0.1  # palm-handle distance (m) and hinge (rad) of "not yet at the handle"
    starts = ends = 0
    first = []
    for o in data.observations:
        o = np.asarray(o)
        h, dist = o[:, OBS_HINGE], np.linalg.norm(o[:, 35:38], axis=1)  # palm - handle
        at90 = np.abs(h - math.pi / 2) <= tol
        if at90.any():
            first.append(int(np.argmax(at90)))
        t = np.where((dist[:-horizon + 1] > far) & (h[:-horizon + 1] < shut))[0]
        starts += len(t)
        ends += int(at90[t + horizon - 1].sum())
    out["reach_windows"] = {"horizon": horizon, "palm_handle_m_above": far, "hinge_rad_below": shut,
                            "windows": starts, "ending_within_tol_of_90": ends,
                            "first_step_within_tol_of_90_median": float(np.median(first))}
    write_record(out, None, module="bench.diagnostics.door_prior", argv=[] if max_episodes is None else [max_episodes])


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else None)
