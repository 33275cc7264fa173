"""Adroit datasets for the harness, all in Minari's hdf5 format.

    python -m data_collection.adroit --task door --source dapg --episodes 5000 [--seed 0] [--out DIR]
        [--dapg-dir DIR] [--deterministic] [--workers N] [--dataset-id ID] [--force] [--reward d4rl|env]
    python -m data_collection.adroit --task door --source human
    python -m data_collection.adroit --task door --source minari --split expert

Sources: `dapg` regenerates a D4RL-style expert set by rolling out the public DAPG expert policy (offline,
resumable); `human` rebuilds the 25 hand_dapg door teleoperation demos; `minari` fetches the D4RL Minari set.
The trainer uses `load_adroit_dataset(task, source="auto")`.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from data_collection import minari_io
from data_collection.adroit_specs import ADROIT_TASKS, adroit_spec
from data_collection.dapg import DapgLoadError, load_demos, load_policy
from data_collection.minari_io import DatasetError
from data_collection.rollout import DoorHold, RolloutConfig, collect_chunks, load_chunk, make_env, remove_partial_dir
from methods.provenance import package_versions

SOURCES = ("dapg", "human", "minari")
SPLITS = ("expert", "human", "cloned")
REWARDS = ("d4rl", "env")
AUTHOR = "dexbench data_collection"
CODE_PERMALINK = ("dexbench data_collection/adroit.py (this harness); policies and demos from "
                  "https://github.com/aravindr93/hand_dapg")

INFO_LAYOUT = (
    "infos['success']: T rows, the env's per-step success flag of step t (state after action t); "
    "infos['state'][key]: T+1 rows, env state (set_env_state keys) at each observation"
)


class UserError(Exception):
    """A mistake in the command line or a missing input: printed as one line, no traceback."""


def dapg_dataset_id(task: str, deterministic: bool = False, reward: str = "d4rl", hold: bool = False) -> str:
    name = ("dapg-expert" + ("-det" if deterministic else "") + ("-hold" if hold else "")
            + ("-envreward" if reward == "env" else ""))
    return f"dexbench/{task}/{name}-v0"


def d4rl_dataset_id(task: str, split: str = "expert") -> str:
    return f"D4RL/{task}/{split}-v2"


HUMAN_DATASET_ID = "dexbench/door/human-v0"


def _versions() -> dict:
    return package_versions(("mujoco", "gymnasium", "gymnasium-robotics", "minari", "numpy", "torch", "h5py"),
                            missing_as_none=True)


def _requirements(versions: dict) -> list[str]:
    return [f"{p}=={versions[p]}" for p in ("mujoco", "gymnasium-robotics") if versions.get(p)]


def _env_spec(task: str, max_episode_steps: int | None = None):
    env = make_env(task, max_episode_steps)
    spec = env.spec
    env.close()
    return spec


class _Stats:
    def __init__(self, spec):
        self.spec, self.successes, self.returns = spec, [], []

    def add(self, success: np.ndarray, rewards: np.ndarray):
        self.successes.append(self.spec.d4rl_episode_success(success))
        self.returns.append(float(np.sum(rewards)))

    def summary(self, reward: str) -> dict:
        n = len(self.returns)
        mean_ret = float(np.mean(self.returns)) if n else float("nan")
        out = {"n_episodes": n, "n_successful_episodes_d4rl_rule": int(np.sum(self.successes)),
               "success_rate_d4rl_rule": float(np.mean(self.successes)) if n else float("nan"),
               "mean_return": mean_ret, "std_return": float(np.std(self.returns)) if n else float("nan")}
        if reward == "d4rl":
            out["normalised_score"] = self.spec.normalised_score(mean_ret)
        return out


def _common_provenance(task, source, reward, argv) -> dict:
    spec = adroit_spec(task)
    return {
        "generator": "data_collection.adroit", "source": source, "task": task, "env_id": spec.env_id,
        "max_episode_steps": spec.max_episode_steps, "reward_convention": reward,
        "reward_note": ("D4RL-comparable: gymnasium-robotics 1.4.2 v1 reward - 0.2 * hand-object distance "
                        "(v1 has the +0.1*dist sign bug, PR #220)" if reward == "d4rl" else
                        "raw gymnasium-robotics 1.4.2 v1 env reward (with its +0.1*dist sign bug)"),
        "info_layout": INFO_LAYOUT, "versions": _versions(),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command_line": " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv)),
        "machine": {"nproc": os.cpu_count(), "platform": platform.platform()},
    }


def _same_build(final: Path, task: str, seed: int, episodes: int, deterministic: bool, reward: str,
                dapg_dir, hold: DoorHold | None = None) -> dict | None:
    """The existing dataset's provenance if it was built with exactly these settings (same policy file), else
    None: rerunning a finished build is then a no-op instead of an error."""
    try:
        prov = json.loads((final / "data" / "metadata.json").read_text())["dexbench_provenance"]
    except (OSError, ValueError, KeyError):
        return None
    want = {"source": "dapg", "task": task, "seed": seed, "n_episodes": episodes, "deterministic": deterministic,
            "reward_convention": reward, "policy_sha256": load_policy(task, dapg_dir).sha256}
    same_hold = prov.get("hold") == (asdict(hold) if hold is not None else None)
    return prov if same_hold and all(prov.get(k) == v for k, v in want.items()) else None


def build_dapg(task: str, episodes: int = 5000, seed: int = 0, root=None, dapg_dir=None,
               deterministic: bool = False, workers: int | None = None, dataset_id: str | None = None,
               force: bool = False, reward: str = "d4rl", chunk_size: int = 50, progress: bool = True,
               argv: list[str] | None = None, hold: DoorHold | None = None) -> dict:
    """Roll out the DAPG expert into a Minari dataset; returns a summary (path, stats, timings). `hold` (door only):
    the scripted holds of a named data arm (`data_collection.rollout.DoorHold`)."""
    if hold is not None and task != "door":
        raise UserError(f"holds exist for the door only (got task {task!r})")
    spec = adroit_spec(task)
    dataset_id = dataset_id or dapg_dataset_id(task, deterministic, reward, hold is not None)
    final = minari_io.dataset_path(root, dataset_id)
    policy = load_policy(task, dapg_dir) if not final.exists() or force else None
    partial = minari_io.partial_path(root, dataset_id)
    if final.exists() and not force:
        done = _same_build(final, task, seed, episodes, deterministic, reward, dapg_dir, hold)
        if done is None:
            raise DatasetError(f"dataset {dataset_id} already exists at {final}; pass --force to overwrite it")
        remove_partial_dir(partial)  # a run killed after the final rename may have left it
        return {"dataset_id": dataset_id, "path": str(final), "stats": done["stats_d4rl_reward"], "unstable":
                done.get("unstable_episodes", []), "collection_seconds": 0.0, "write_seconds": 0.0,
                "chunks": {"reused": 0, "generated": 0}, "already_built": True}
    cfg = RolloutConfig(task, seed, episodes, deterministic, policy.sha256, chunk_size, hold)
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    chunks = collect_chunks(cfg, policy, partial, workers=workers, progress=progress)
    t_collect = time.perf_counter() - t0
    stats = _Stats(spec)
    unstable: list[int] = []
    hold_goals: list[float | None] = []
    hold_steps: list[int] = []

    def batches():
        for (start, stop), path in zip(cfg.chunk_ranges(), chunks["paths"]):
            data = load_chunk(path, cfg, start, stop)
            buffers = []
            for j in range(stop - start):
                ep = {k: v[j] for k, v in data.items()}
                r = ep["env_rewards"]
                rewards = spec.d4rl_reward(r, ep["observations"][1:]) if reward == "d4rl" else r
                stats.add(ep["success"], spec.d4rl_reward(r, ep["observations"][1:]))
                if ep["unstable"]:
                    unstable.append(start + j)
                if hold is not None:
                    g = float(ep["hold_goal_deg"])
                    hold_goals.append(None if np.isnan(g) else round(g, 2))
                    hold_steps.append(int(ep["hold_step"]))
                buffers.append(minari_io.episode_buffer(ep, start + j, int(ep["episode_seeds"]), rewards))
            yield buffers

    versions = _versions()

    def extra():
        prov = _common_provenance(task, "dapg", reward, argv)
        prov.update({
            "seed": seed, "episode_seeding": "episode i: env.reset(seed=seed+i), noise rng default_rng(seed+i)",
            "n_episodes": episodes, "deterministic": deterministic,
            "actions": ("policy mean" if deterministic else "mean + exp(log_std) * N(0,1) (the policy's own noise)")
                       + ", clipped to [-1,1], stored as stepped (float32)",
            "policy_file": Path(policy.path).name, "policy_sha256": policy.sha256,
            "policy_layers": list(policy.layer_sizes), "chunk_size": chunk_size, "workers": workers,
            "collection_seconds": round(t_collect, 2),
            "chunks_reused": chunks["reused"], "chunks_generated": chunks["generated"],
            "stats_d4rl_reward": stats.summary("d4rl"),
            "unstable_episodes": unstable,  # MuJoCo reported NaN/huge qacc (and reset itself) in these
        })
        if hold is not None:  # per episode: the hold's goal (None: a full swing) and its first held step (-1: none)
            prov.update(hold=asdict(hold), hold_goals_deg=hold_goals, hold_steps=hold_steps)
        return {"dexbench_provenance": prov}

    t1 = time.perf_counter()
    env_spec = _env_spec(task)
    path = minari_io.write_dataset(
        dataset_id, root, batches(), env_spec,
        dict(algorithm_name=f"DAPG expert policy (hand_dapg {task}-v0)"
             + (", deterministic" if deterministic else ", sampled"),
             author={AUTHOR}, code_permalink=CODE_PERMALINK,
             description=f"{episodes} episodes of the DAPG expert on {spec.env_id} "
                         f"({spec.max_episode_steps} steps each), regenerated offline; reward: {reward}. "
                         "See metadata['dexbench_provenance'].",
             ref_min_score=spec.ref_min_score, ref_max_score=spec.ref_max_score,
             requirements=_requirements(versions)),
        extra, force=force)
    remove_partial_dir(partial)
    t_write = time.perf_counter() - t1
    if unstable:
        print(f"warning: MuJoCo went unstable in {len(unstable)} episodes (listed in the provenance)",
              file=sys.stderr)
    return {"dataset_id": dataset_id, "path": str(path), "stats": stats.summary("d4rl"), "unstable": unstable,
            "collection_seconds": t_collect, "write_seconds": t_write, "chunks": chunks,
            "hold_steps": hold_steps if hold is not None else None}


def build_human(root=None, dapg_dir=None, dataset_id: str | None = None, force: bool = False,
                reward: str = "d4rl", argv: list[str] | None = None) -> dict:
    from data_collection.human import human_episodes

    spec = adroit_spec("door")
    dataset_id = dataset_id or (HUMAN_DATASET_ID if reward == "d4rl" else "dexbench/door/human-envreward-v0")
    final = minari_io.dataset_path(root, dataset_id)
    if final.exists() and not force:
        raise DatasetError(f"dataset {dataset_id} already exists at {final}; pass --force to overwrite it")
    demos, sha = load_demos("door", dapg_dir)
    stats, reports = _Stats(spec), []

    def batches():
        for k, (ep, rep) in enumerate(human_episodes(demos, reward)):
            d4rl = ep["rewards"] if reward == "d4rl" else ep["rewards"] - 0.2 * spec.hand_object_distance(
                ep["observations"][1:])
            stats.add(ep["success"], d4rl)
            reports.append(rep)
            yield [minari_io.episode_buffer(ep, k, None, ep["rewards"])]

    def extra():
        prov = _common_provenance("door", "human", reward, argv)
        prov.update({
            "demos_file": "door-v0_demos.pickle", "demos_sha256": sha, "n_episodes": len(demos),
            "observations": "the T recorded observations plus one appended: the observation produced by "
                            "replaying the last recorded action open-loop (Minari needs T+1)",
            "start_state": "rebuilt from observations[0] (stored qpos is zeros); qpos[0] (ARTz) solved from the "
                           "palm position; qvel 0",
            "rewards": "recorded hand_dapg rewards (D4RL sign)" if reward == "d4rl" else
                       "recorded + 0.2 * hand-handle distance (v1 convention)",
            "actions": "recorded, clipped to [-1,1] (the env clips the same way)",
            "success": "per step, hinge >= 1.35 rad in the recorded observation after the step",
            "state": "env state rows of the open-loop replay",
            "stats_d4rl_reward": stats.summary("d4rl"),
            "per_demo_replay": reports,
            "n_demos_d4rl_success_recorded": int(sum(r["recorded_success"] for r in reports)),
            "n_demos_d4rl_success_replayed": int(sum(r["replay_success"] for r in reports)),
        })
        return {"dexbench_provenance": prov}

    env_spec = _env_spec("door")
    path = minari_io.write_dataset(
        dataset_id, root, batches(), env_spec,
        dict(algorithm_name="human teleoperation (hand_dapg door-v0 demos)", author={AUTHOR},
             code_permalink=CODE_PERMALINK,
             description="The 25 hand_dapg door teleoperation demos, start states rebuilt, one replayed final "
                         "observation appended. See metadata['dexbench_provenance'].",
             ref_min_score=spec.ref_min_score, ref_max_score=spec.ref_max_score,
             requirements=_requirements(_versions())),
        extra, force=force)
    remove_partial_dir(minari_io.partial_path(root, dataset_id))
    return {"dataset_id": dataset_id, "path": str(path), "stats": stats.summary("d4rl"), "replay": reports}


def load_adroit_dataset(task: str, source: str = "auto", root=None):
    """The Minari dataset the trainer uses for `task`.

    auto: a local D4RL/<task>/expert-v2, else a local dexbench/<task>/dapg-expert-v0, else a clear error with the
    command that builds it. minari: the D4RL expert set (downloaded if possible). dapg / human: the local
    dexbench set.
    """
    adroit_spec(task)
    if source == "auto":
        for dataset_id in (d4rl_dataset_id(task), dapg_dataset_id(task)):
            if minari_io.local_exists(dataset_id, root):
                return minari_io.load_local(dataset_id, root)
        where = minari_io.resolve_root(root)
        raise DatasetError(
            f"no {task} expert dataset in {where} (looked for {d4rl_dataset_id(task)} and {dapg_dataset_id(task)}); "
            f"build one offline with `python -m data_collection.adroit --task {task} --source dapg"
            + (f" --out {where}`" if root is not None else "`")
        )
    if source == "minari":
        return minari_io.load_or_download(d4rl_dataset_id(task), root)
    if source in ("dapg", "human"):
        if source == "human" and task != "door":
            raise DatasetError("human demos exist for door only")
        dataset_id = dapg_dataset_id(task) if source == "dapg" else HUMAN_DATASET_ID
        if not minari_io.local_exists(dataset_id, root):
            raise DatasetError(f"{dataset_id} is not in {minari_io.resolve_root(root)}; build it with "
                               f"`python -m data_collection.adroit --task {task} --source {source}`")
        return minari_io.load_local(dataset_id, root)
    raise DatasetError(f"unknown source {source!r}; valid: auto, minari, dapg, human")


# ----- CLI -----------------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UserError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m data_collection.adroit", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help=f"one of {', '.join(ADROIT_TASKS)}")
    p.add_argument("--source", default="dapg", help=f"one of {', '.join(SOURCES)} (default dapg)")
    p.add_argument("--episodes", type=int, default=5000, help="dapg: number of episodes (default 5000)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded seed+i (default 0)")
    p.add_argument("--out", default=None, help="datasets root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--dapg-dir", default=None, help="hand_dapg dapg/ folder (default $HAND_DAPG_DIR)")
    p.add_argument("--deterministic", action="store_true", help="dapg: mean actions instead of sampled ones")
    p.add_argument("--workers", type=int, default=None, help="dapg: worker processes (default os.cpu_count())")
    p.add_argument("--dataset-id", default=None, help="override the dataset id")
    p.add_argument("--force", action="store_true", help="overwrite an existing dataset")
    p.add_argument("--split", default="expert", help=f"minari: one of {', '.join(SPLITS)}")
    p.add_argument("--reward", default="d4rl", help="d4rl (D4RL-comparable, default) or env (raw v1 reward)")
    p.add_argument("--chunk-size", type=int, default=50, help="dapg: episodes per resumable chunk (default 50)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--hold-fraction", type=float, default=0.0,
                   help="door, a named data arm: this share of the episodes stops the door at a drawn goal with a "
                        "scripted hold (data_collection.rollout.DoorHold; default 0: none)")
    p.add_argument("--hold-goals", type=float, nargs=2, default=(25.0, 85.0), metavar=("LO", "HI"),
                   help="degrees: the hold goals' range (default 25 85)")
    return p


def _validate(a) -> None:
    if a.task not in ADROIT_TASKS:
        raise UserError(f"unknown task {a.task!r}; valid tasks: {', '.join(ADROIT_TASKS)}")
    if a.source not in SOURCES:
        raise UserError(f"unknown source {a.source!r}; valid sources: {', '.join(SOURCES)}")
    if a.episodes <= 0:
        raise UserError(f"--episodes must be positive (got {a.episodes})")
    if a.seed < 0:
        raise UserError(f"--seed must be non-negative (got {a.seed})")
    if a.workers is not None and a.workers <= 0:
        raise UserError(f"--workers must be positive (got {a.workers})")
    if a.chunk_size <= 0:
        raise UserError(f"--chunk-size must be positive (got {a.chunk_size})")
    if a.reward not in REWARDS:
        raise UserError(f"unknown reward {a.reward!r}; valid: {', '.join(REWARDS)}")
    if a.split not in SPLITS:
        raise UserError(f"unknown split {a.split!r}; valid: {', '.join(SPLITS)}")
    if a.source == "human" and a.task != "door":
        raise UserError("--source human exists for door only (the hand_dapg door teleoperation demos)")
    if not 0.0 <= a.hold_fraction <= 1.0:
        raise UserError(f"--hold-fraction must be in [0, 1] (got {a.hold_fraction})")
    if a.hold_fraction and (a.task != "door" or a.source != "dapg"):
        raise UserError("--hold-fraction exists for --task door --source dapg only")
    if not 0.0 < a.hold_goals[0] <= a.hold_goals[1]:
        raise UserError(f"--hold-goals must be 0 < LO <= HI degrees (got {a.hold_goals[0]} {a.hold_goals[1]})")
    if a.dapg_dir is not None and not Path(a.dapg_dir).is_dir():
        raise UserError(f"--dapg-dir {a.dapg_dir} is not a directory")


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    full_cmd = ["python", "-m", "data_collection.adroit", *argv_list]
    try:
        a = _parser().parse_args(argv_list)
        _validate(a)
        if a.source == "dapg":
            hold = DoorHold(a.hold_fraction, *a.hold_goals) if a.hold_fraction else None
            out = build_dapg(a.task, a.episodes, a.seed, a.out, a.dapg_dir, a.deterministic, a.workers,
                             a.dataset_id, a.force, a.reward, a.chunk_size, not a.no_progress, full_cmd, hold)
            s = out["stats"]
            verb = "already built (same settings):" if out.get("already_built") else "wrote"
            print(f"{verb} {out['dataset_id']} at {out['path']}: {s['n_episodes']} episodes, D4RL success "
                  f"{s['success_rate_d4rl_rule']:.3f}, mean return {s['mean_return']:.1f} "
                  f"(normalised {s['normalised_score']:.1f}), {out['collection_seconds']:.1f} s rollouts")
        elif a.source == "human":
            out = build_human(a.out, a.dapg_dir, a.dataset_id, a.force, a.reward, full_cmd)
            s = out["stats"]
            print(f"wrote {out['dataset_id']} to {out['path']}: {s['n_episodes']} demos, "
                  f"{s['n_successful_episodes_d4rl_rule']} meet the D4RL success rule")
        else:
            dataset_id = a.dataset_id or d4rl_dataset_id(a.task, a.split)
            ds = minari_io.load_or_download(dataset_id, a.out)
            print(f"{dataset_id}: {ds.total_episodes} episodes, {ds.total_steps} steps at "
                  f"{minari_io.dataset_path(a.out, dataset_id)}")
        return 0
    except (UserError, DapgLoadError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished chunks are kept, rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
