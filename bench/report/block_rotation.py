"""Block cells against their starting point: the rotation error each episode started with and ended with.

The block starts at a random yaw, so a final rotation error alone does not say whether a planner turned the block
toward its goal. Leaving the block where it starts scores the start error, so that is the baseline to read the final
error against. For every episode of the stored cells, the task's env is reset with the episode's seed (the
protocol's start and goal), and the env's rotation distance is taken from the start and from the recorded final
block quaternion (`final_goal_quantity`) to the goal.

    python -m bench.report.block_rotation --store results/cpu/store --task block_half [--methods dexhanddiff,...]
        [--records RUN.json ...]   # bench.run records too, e.g. the in-distribution control (--split train_side)
"""
from __future__ import annotations

import sys

import numpy as np

from bench.report.episodes import report_main
from bench.tasks.block import rotation_error


def start_errors(task, seeds, goals) -> np.ndarray:
    """Rotation error (rad) between the block right after the seeded reset and the episode's recorded goal
    quaternion, per seed. The seed alone sets the start, so one env serves every episode."""
    out = []
    env = task.make_env()
    try:
        for seed, goal in zip(seeds, goals):
            obs, _ = env.reset(seed=int(seed))
            out.append(float(rotation_error(obs["achieved_goal"][3:7], np.asarray(goal, dtype=np.float64))))
    finally:
        env.close()
    return np.asarray(out)


def summarise(task, episodes: list[dict]) -> dict:
    start = start_errors(task, [e["seed"] for e in episodes], [e["goal"] for e in episodes])
    final = np.asarray([float(rotation_error(e["final_goal_quantity"], e["goal"])) for e in episodes])
    q = np.asarray([e["final_goal_quantity"] for e in episodes], dtype=np.float64)
    # the angle between the block's own z axis and world z: how far the block tipped over
    tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0)))
    tol = task.rule.predicate.rot_tol
    return {
        "episodes": len(episodes), "success": float(np.mean([e["success"] for e in episodes])),
        "start_error_median": float(np.median(start)), "final_error_median": float(np.median(final)),
        "final_closer_than_start": float(np.mean(final < start)),
        "median_reduction": float(np.median(start - final)),
        "final_error_min": float(final.min()), "start_error_min": float(start.min()),
        "final_within_0.5": float(np.mean(final < 0.5)), "start_within_0.5": float(np.mean(start < 0.5)),
        "final_tilt_median_deg": float(np.median(tilt)), "tipped_over_45deg": float(np.mean(tilt > 45.0)),
        "rot_tol": tol,
    }


def main(argv=None) -> int:
    return report_main("python -m bench.report.block_rotation", __doc__, ["block_half", "block_full"], summarise, argv)


if __name__ == "__main__":
    sys.exit(main())
