"""Relocate cells against their starting point: where each episode's ball started, where it ended, which side.

A final distance |ball - target| alone does not say what a planner did with the ball. The half-side split trains on
targets right of x = 0 and tests on targets left of it, so the telling question is where the ball went: lifted toward
the left-side target, carried to the right (where every training target was), left on the table, or dropped off it.
For every episode of the stored cells, the task's env is reset with the episode's seed (the protocol's start and
goal) to read the ball's start, and the ball's end is the recorded final ball - target (`final_goal_quantity`) plus
the recorded target (`goal`).

    python -m bench.report.relocate_ball --store results/cpu/store --task relocate_half [--methods dexhanddiff,...]
        [--records RUN.json ...]   # bench.run records too, e.g. the in-distribution control (--split train_side)
"""
from __future__ import annotations

import sys

import numpy as np

from bench.report.episodes import report_main

BALL_REST_Z = 0.035  # the ball's centre height resting on the table (the env's reset puts it there)
LIFTED_Z = 0.08  # a ball centre this high is off the table surface: held or thrown
OFF_TABLE_Z = -0.05  # a ball centre this low has fallen off the table


def start_positions(task, seeds) -> np.ndarray:
    """The ball's world position right after the seeded reset, per seed (one env serves every episode)."""
    env = task.make_env()
    try:
        out = []
        for seed in seeds:
            env.reset(seed=int(seed))
            out.append(np.asarray(env.unwrapped.get_env_state()["obj_pos"], dtype=np.float64).copy())
    finally:
        env.close()
    return np.asarray(out)


def summarise(task, episodes: list[dict]) -> dict:
    target = np.asarray([e["goal"] for e in episodes], dtype=np.float64)
    end = np.asarray([e["final_goal_quantity"] for e in episodes], dtype=np.float64) + target
    start = start_positions(task, [e["seed"] for e in episodes])
    d_start = np.linalg.norm(start - target, axis=1)
    d_end = np.linalg.norm(end - target, axis=1)
    on_table = (end[:, 2] > OFF_TABLE_Z)
    lifted = end[:, 2] > LIFTED_Z
    sign = task.split.train_sign if task.split is not None else 1
    return {
        "episodes": len(episodes), "success": float(np.mean([e["success"] for e in episodes])),
        "dist_tol": task.rule.predicate.dist_tol,
        "start_dist_median": float(np.median(d_start)), "final_dist_median": float(np.median(d_end)),
        "final_dist_min": float(d_end.min()), "final_closer_than_start": float(np.mean(d_end < d_start)),
        "target_x_median": float(np.median(target[:, 0])),
        "start_ball_x_median": float(np.median(start[:, 0])), "final_ball_x_median": float(np.median(end[:, 0])),
        "final_on_train_side": float(np.mean(np.sign(end[:, 0]) == sign)),
        "start_on_train_side": float(np.mean(np.sign(start[:, 0]) == sign)),
        "final_lifted": float(np.mean(lifted)),
        "final_lifted_on_train_side": float(np.mean(lifted & (np.sign(end[:, 0]) == sign))),
        "final_lifted_on_test_side": float(np.mean(lifted & (np.sign(end[:, 0]) == -sign))),
        "final_resting_on_table": float(np.mean(on_table & ~lifted)),
        "final_off_table": float(np.mean(~on_table)),
        "final_ball_x_median_lifted": float(np.median(end[lifted, 0])) if lifted.any() else None,
        "final_ball_z_median_lifted": float(np.median(end[lifted, 2])) if lifted.any() else None,
        "thresholds": {"ball_rest_z": BALL_REST_Z, "lifted_z": LIFTED_Z, "off_table_z": OFF_TABLE_Z},
    }


def main(argv=None) -> int:
    return report_main("python -m bench.report.relocate_ball", __doc__, ["relocate_half", "relocate_full"], summarise,
                       argv)


if __name__ == "__main__":
    sys.exit(main())
