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

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.sweep.store import Store
from bench.tasks import get_task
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


def cells_by_method(store: Store, task_id: str, methods=None) -> dict[str, list[dict]]:
    """Episodes of every stored cell of `task_id`, per (method, model key, evaluation split)."""
    out: dict[str, list[dict]] = defaultdict(list)
    for key in store.keys():
        rec = store.get(key)
        if rec is None or rec.get("task") != task_id or (methods and rec.get("method") not in methods):
            continue
        split = rec.get("eval_config", {}).get("split", "test")
        out[f"{rec['method']} ({rec['model_key']}, {split} split)"].extend(rec["episodes"])
    return dict(sorted(out.items()))


def records_by_method(paths, task_id: str, methods=None) -> dict[str, list[dict]]:
    """Episodes of `bench.run` record files (e.g. an in-distribution control, which no sweep stores), grouped as
    `cells_by_method` groups stored cells."""
    out: dict[str, list[dict]] = defaultdict(list)
    for path in paths:
        try:
            rec = json.loads(Path(path).read_text())
            if rec.get("task") != task_id or (methods and rec.get("method") not in methods):
                continue
            name = f"{rec['method']} ({rec['checkpoint']['key']}, {rec['eval_config'].get('split', 'test')} split)"
            out[name].extend(rec["episodes"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise SystemExit(f"error: {path} is not a bench.run record ({type(e).__name__}: {e})") from None
    return dict(sorted(out.items()))


def episode_groups(a, task_id: str) -> dict[str, list[dict]]:
    methods = a.methods.split(",") if a.methods else None
    groups = cells_by_method(Store(a.store), task_id, methods) if a.store else {}
    return {**groups, **records_by_method(a.records or [], task_id, methods)}


def add_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", default=None, help="a sweep store: every cell of the task")
    p.add_argument("--records", nargs="*", default=None, metavar="FILE", help="bench.run record files (JSON)")
    p.add_argument("--methods", default=None, help="comma-separated method ids (default: every one found)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.report.block_rotation", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="block_half", choices=["block_half", "block_full"])
    add_source_args(p)
    a = p.parse_args(argv)
    task = get_task(a.task)
    groups = episode_groups(a, a.task)
    if not groups:
        print(f"error: no {a.task} cells in {a.store or 'no store'} or {len(a.records or [])} record files",
              file=sys.stderr)
        return 2
    print(json.dumps({name: summarise(task, eps) for name, eps in groups.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
