"""The data prior of a task: what imitating its training data, with no goal adaptation, would score on its test goals.

For every test goal of the protocol's seeds (the goals `TaskEnv` draws for `episode_seed(try, seed, split)`) and every
training episode, the episode's recorded observations are relabelled to that goal (`GoalSpace.relabel`: only the
entries that encode the goal change) and scored with the task's own success rule. Two numbers follow:

* ``random_demo``: the mean over (goal, episode) pairs, the success of a planner that reproduces a random training
  episode whatever the goal;
* ``best_demo``: the share of test goals that at least one training episode meets, an upper bound for any planner
  that only reproduces training trajectories (it would also have to pick the right one).

A half-side split trains on one side and tests on the other, so both numbers say how much of a score needs real
adaptation. With `--split train_side` they are the same numbers for the in-distribution control's goals.

Relabelling is exact only where the goal does not act on the physics, true of every Adroit task here (the pen and
relocate targets are sites the hand never touches; the door angle and nail depth are scoring targets), and of the
block (its target is a visual body without contacts, and the flat observation does not hold the goal).

    python -m bench.diagnostics.data_prior --task pen_half [--source dapg] [--max-episodes N] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bench.data import DataError, training_episodes
from bench.evaluation import EVAL_SEED_BASE, GOAL_SIDE, EvalConfig, episode_seed

PROTOCOL = EvalConfig()  # 3 tries x 10 seeds
from bench.tasks import get_task


def test_goals(task, tries: int = PROTOCOL.tries, seeds: int = PROTOCOL.seeds, split: str = "test") -> list:
    """The goals the evaluation protocol draws for `tries` x `seeds` episodes of `split`."""
    side = GOAL_SIDE[split]
    return [task.sample_goal_for_seed(episode_seed(t, s, split), side) for t in range(tries) for s in range(seeds)]


def score_matrix(task, observations, goal_vectors, goals) -> np.ndarray:
    """success[g, e]: training episode e, relabelled to test goal g, meets the task's rule."""
    space = task.goal_space
    out = np.zeros((len(goals), len(observations)), dtype=bool)
    for g, goal in enumerate(goals):
        new = task.goal_vector(goal)
        for e, (obs, old) in enumerate(zip(observations, goal_vectors)):
            post = np.asarray(obs)[1:]  # the rule reads post-step observations; row 0 is the reset
            out[g, e] = task.evaluate(space.rule_observations(space.relabel(post, old, new)), goal)
    return out


def data_prior(task_id: str, source: str = "auto", root=None, max_episodes: int | None = None,
               tries: int = PROTOCOL.tries, seeds: int = PROTOCOL.seeds, split: str = "test") -> dict:
    task = get_task(task_id)
    t0 = time.perf_counter()
    data = training_episodes(task, source=source, root=root, max_episodes=max_episodes)
    goals = test_goals(task, tries, seeds, split)
    ok = score_matrix(task, data.observations, data.goals, goals)
    return {
        "task": task.id, "dataset": data.dataset_id, "dataset_hash": data.dataset_hash,
        "train_episodes": len(data.observations), "split": split, "goals": len(goals),
        "train_side": None if task.split is None else task.split.train_side,
        "test_side": None if task.split is None else task.split.test_side,
        "random_demo": float(ok.mean()), "best_demo": float(ok.any(axis=1).mean()),
        "per_goal_share": [float(x) for x in ok.mean(axis=1)],
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.diagnostics.data_prior", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, action="append", help="task id (repeatable)")
    p.add_argument("--source", default="auto", help="dataset source (auto, minari, dapg)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--max-episodes", type=int, default=None)
    p.add_argument("--tries", type=int, default=PROTOCOL.tries)
    p.add_argument("--seeds", type=int, default=PROTOCOL.seeds)
    p.add_argument("--split", default="test", choices=list(EVAL_SEED_BASE),
                   help="whose goals: test (reported), tune, or train_side (the in-distribution control's)")
    p.add_argument("--out", default=None, help="write the JSON here (default: print it)")
    a = p.parse_args(argv)
    try:
        rows = [data_prior(t, a.source, a.data_root, a.max_episodes, a.tries, a.seeds, a.split) for t in a.task]
    except (DataError, KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from methods.provenance import write_record

    write_record({"tasks": rows}, a.out, module="bench.diagnostics.data_prior", argv=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
