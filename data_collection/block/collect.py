"""Roll the block expert out into the Minari dataset `dexbench/block-rotate-z/tqc-expert-v0`.

Try i is seeded `seed + i` (env reset seed and, for the random / stochastic policy, the action rng), so what a try
holds depends neither on chunking nor on interruptions. Only tries that succeed under the task's rule
(`spec.rotated_at_final_step`, the block tasks' rule: the env's is_success at the final step) are kept, in try order, until
`episodes` are kept (unless keep_all). Tries run in resumable chunks of `chunk_size` under
`<out>/.partial/<dataset-id>/` (the pattern of data_collection.rollout), written atomically.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from data_collection import minari_io
from data_collection.block import env as benv
from data_collection.block.spec import DATASET_ID, ENV_ID, MAX_STEPS, SUCCESS_RULE, rotated_at_final_step
from data_collection.minari_io import DatasetError
from data_collection.rollout import chunk_name, prepare_partial_dir, remove_partial_dir
from methods.provenance import REPO

DEFAULT_POLICY = REPO / "results" / "block_expert" / "actor.safetensors"
RANDOM = "random"
RANDOM_DATASET_ID = "dexbench/block-rotate-z/random-v0"
OBS_KEYS = ("observation", "achieved_goal", "desired_goal")
CHUNK_FORMAT = 1
AUTHOR = "dexbench data_collection"
INFO_LAYOUT = ("observations: dict like the env (observation 61, achieved_goal 7, desired_goal 7), T+1 rows; "
               "infos['is_success']: T rows, the env's flag after action t; infos['state'][qpos|qvel|time|ctrl|goal]: "
               "T+1 rows, the MuJoCo state at each observation (restore qpos, qvel, time, ctrl, env.unwrapped.goal, "
               "then mj_forward: data_collection.block.env.set_replay_state)")


class CollectError(RuntimeError):
    """A user-facing collection problem (missing policy, too many tries)."""


TRAIN_HINT = ("train one with `python -m data_collection.block train --config fast` (it writes "
              "<run-dir>/actor.safetensors once the evaluation success reaches --target), then pass "
              "--policy <run-dir>/actor.safetensors or commit it as results/block_expert/actor.safetensors")


class RandomPolicy:
    """Uniform random actions: ONLY for smoke tests of the pipeline."""

    name, sha256, kind = RANDOM, RANDOM, "random"
    meta: dict = {}

    def act(self, obs, rng):
        return rng.uniform(-1.0, 1.0, size=20).astype(np.float32)


class ExpertPolicy:
    kind = "tqc-expert"

    def __init__(self, path, deterministic: bool = True):
        from data_collection.block.expert import BlockExpert

        self.expert = BlockExpert(path)
        self.name, self.sha256, self.meta = str(path), self.expert.sha256, self.expert.meta
        self.deterministic = deterministic

    def act(self, obs, rng):
        return self.expert.act(obs) if self.deterministic else self.expert.sample(obs, rng)


def load_policy(spec: str | os.PathLike | None, deterministic: bool = True):
    if spec == RANDOM:
        return RandomPolicy()
    path = Path(spec) if spec is not None else DEFAULT_POLICY
    if not path.is_file():
        what = "no committed block expert at " if spec is None else "no actor file "
        raise CollectError(f"{what}{path}; {TRAIN_HINT}")
    try:
        return ExpertPolicy(path, deterministic)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise CollectError(f"cannot load the actor {path}: {exc}") from None


def rollout_episode(env, policy, seed: int, goal_hook=None) -> dict:
    """One 100-step episode. `goal_hook(seed)` (tests only) may return a goal quaternion applied after reset the way
    bench's BlockGoalSpace.apply does (env.unwrapped.goal[3:7]); the env then scores the episode as usual."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    if goal_hook is not None and (quat := goal_hook(seed)) is not None:
        u = env.unwrapped
        g = np.asarray(u.goal, dtype=np.float64).copy()
        g[3:7] = quat
        u.goal = g
        obs = u._get_obs()
    T = MAX_STEPS
    ep = {f"obs/{k}": np.empty((T + 1, obs[k].shape[0])) for k in OBS_KEYS}
    ep["actions"] = np.empty((T, 20), dtype=np.float32)
    ep["rewards"], ep["is_success"] = np.empty(T), np.zeros(T, dtype=bool)
    states = [benv.replay_state(env)]
    for k in OBS_KEYS:
        ep[f"obs/{k}"][0] = obs[k]
    for t in range(T):
        action = np.clip(policy.act(obs, rng), -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        for k in OBS_KEYS:
            ep[f"obs/{k}"][t + 1] = obs[k]
        ep["actions"][t], ep["rewards"][t], ep["is_success"][t] = action, reward, bool(info["is_success"])
        states.append(benv.replay_state(env))
        if terminated or (truncated and t != T - 1):
            raise RuntimeError(f"{ENV_ID} ended the episode at step {t + 1} of {T}")
    for k in benv.REPLAY_KEYS:
        ep[f"state/{k}"] = np.stack([s[k] for s in states])
    return ep


def episode_success(ep: dict) -> bool:
    """The task's verdict on a recorded episode (post-step observations, goal from desired_goal[0])."""
    return rotated_at_final_step(ep["obs/achieved_goal"][1:], ep["obs/desired_goal"][0, 3:7])


def keep_successful(verdicts, needed: int | None) -> list[int]:
    """Indices (in try order) of the first `needed` successful tries (all of them when needed is None)."""
    kept = [i for i, ok in enumerate(verdicts) if ok]
    return kept if needed is None else kept[:needed]


class _Cfg:
    def __init__(self, **kw):
        self.kw = kw

    def identity(self) -> dict:
        import mujoco

        return {**self.kw, "env_id": ENV_ID, "mujoco": mujoco.__version__, "chunk_format": CHUNK_FORMAT}


def _run_chunk(env, policy, seeds, keep_all: bool, goal_hook, path: Path) -> dict:
    eps = [rollout_episode(env, policy, int(s), goal_hook) for s in seeds]
    verdicts = np.array([episode_success(e) for e in eps], dtype=bool)
    flags = np.array([bool(e["is_success"][-1]) for e in eps], dtype=bool)
    keep = list(range(len(eps))) if keep_all else [i for i in range(len(eps)) if verdicts[i]]
    arrays = {"seeds": np.asarray(seeds, dtype=np.int64), "verdicts": verdicts, "final_flags": flags,
              "kept": np.asarray(keep, dtype=np.int64)}
    for key in eps[0]:
        arrays[key] = np.stack([eps[i][key] for i in keep]) if keep else np.zeros((0, *eps[0][key].shape))
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return arrays


def _load_chunk(path: Path, seeds) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        if not np.array_equal(data["seeds"], np.asarray(seeds)):
            raise ValueError("seeds differ")
        return data
    except (OSError, ValueError, KeyError, EOFError) as exc:
        print(f"warning: chunk {path} unreadable ({type(exc).__name__}: {exc}); regenerating", file=sys.stderr)
        return None


def collect(episodes: int = 5000, out=None, policy=None, seed: int = 0, deterministic: bool = True,
            keep_all: bool = False, max_tries: int | None = None, chunk_size: int = 50,
            dataset_id: str | None = None, force: bool = False, progress: bool = True, goal_hook=None,
            argv: list[str] | None = None) -> dict:
    pol = load_policy(policy, deterministic)
    is_random = pol.kind == "random"
    dataset_id = dataset_id or (RANDOM_DATASET_ID if is_random else DATASET_ID)
    if is_random and "random" not in dataset_id:
        print(f"warning: writing RANDOM-policy episodes under {dataset_id} (smoke tests only; the provenance says "
              "so)", file=sys.stderr)
    final = minari_io.dataset_path(out, dataset_id)
    if final.exists() and not force:
        raise DatasetError(f"dataset {dataset_id} already exists at {final}; pass --force to overwrite it")
    max_tries = max_tries or (episodes if keep_all else 20 * episodes)
    cfg = _Cfg(policy_sha256=pol.sha256, seed=seed, deterministic=deterministic, keep_all=keep_all,
               chunk_size=chunk_size, goal_hook=getattr(goal_hook, "__name__", None) if goal_hook else None)
    partial = minari_io.partial_path(out, dataset_id)
    prepare_partial_dir(partial, cfg)
    env = benv.make_env()
    chunks, kept, tries, reused = [], 0, 0, 0
    t0 = time.perf_counter()
    try:
        while kept < episodes and tries < max_tries:
            start = tries
            stop = min(start + chunk_size, max_tries if not keep_all else episodes)
            seeds = np.arange(seed + start, seed + stop)
            path = partial / chunk_name(start, stop)
            data = _load_chunk(path, seeds) if path.exists() else None
            if data is None:
                data = _run_chunk(env, pol, seeds, keep_all, goal_hook, path)
            else:
                reused += 1
            chunks.append(data)
            tries, kept = stop, kept + len(data["kept"])
            if progress:
                rate = sum(int(c["verdicts"].sum()) for c in chunks) / tries
                print(f"[block collect] {tries} tries, {kept} kept (success {rate:.3f}), "
                      f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    finally:
        env.close()
    t_collect = time.perf_counter() - t0
    if kept < episodes:
        raise CollectError(f"only {kept} successful episodes in {tries} tries (cap --max-tries {max_tries}); "
                           "finished chunks are kept: raise --max-tries and rerun to continue")
    verdicts = np.concatenate([c["verdicts"] for c in chunks])
    flags = np.concatenate([c["final_flags"] for c in chunks])

    def batches():
        n = 0
        for c in chunks:
            buffers = []
            for j in range(len(c["kept"])):
                if n >= episodes:
                    break
                ep = {k: v[j] for k, v in c.items() if k not in ("seeds", "verdicts", "final_flags", "kept")}
                ep["observations"] = {k: ep.pop(f"obs/{k}") for k in OBS_KEYS}
                s = int(c["seeds"][c["kept"][j]])
                buffers.append(minari_io.episode_buffer(ep, n, s, ep["rewards"], success_key="is_success"))
                n += 1
            yield buffers

    versions = benv.versions()
    source = "random" if is_random else "tqc-expert"

    def extra():
        prov = {
            "generator": "data_collection.block collect", "source": source, "env_id": ENV_ID,
            "max_episode_steps": MAX_STEPS, "reward": "the env's sparse reward (-1 per step unless successful)",
            "policy": ("uniform random actions U(-1,1), rng default_rng(seed+i): SMOKE TESTS ONLY, not an expert"
                       if is_random else pol.name),
            "policy_sha256": pol.sha256, "policy_meta": {k: pol.meta.get(k) for k in
                                                         ("config", "steps", "eval", "wall_s", "hyperparameters")},
            "deterministic": deterministic, "seed": seed,
            "episode_seeding": "try i: env.reset(seed=seed+i), action rng default_rng(seed+i)",
            "success_rule": SUCCESS_RULE, "keep_all": keep_all,
            "tries": int(tries), "kept": int(episodes), "n_successful_tries": int(verdicts.sum()),
            "success_rate": float(verdicts.mean()),
            "rule_vs_info_flag_mismatches": int((verdicts != flags).sum()),
            "max_tries": max_tries, "chunk_size": chunk_size, "chunks_reused": reused,
            "collection_seconds": round(t_collect, 2), "goal_hook": cfg.kw["goal_hook"],
            "info_layout": INFO_LAYOUT, "versions": versions,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "command_line": " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv)),
            "machine": {"nproc": os.cpu_count(), "platform": platform.platform()},
        }
        return {"dexbench_provenance": prov}

    env_spec = benv.make_env().spec
    what = "uniform random actions (SMOKE TEST ONLY)" if is_random else "TQC+HER expert actor"
    path = minari_io.write_dataset(
        dataset_id, out, batches(), env_spec,
        dict(algorithm_name=what + ("" if is_random else (", deterministic" if deterministic else ", sampled")),
             author={AUTHOR}, code_permalink="dexbench data_collection/block (this harness)",
             description=f"{episodes} {'' if keep_all else 'successful '}episodes of {what} on {ENV_ID} "
                         f"({MAX_STEPS} steps each). See metadata['dexbench_provenance'].",
             ref_min_score=-float(MAX_STEPS), ref_max_score=0.0,
             requirements=[f"{p}=={versions[p]}" for p in ("mujoco", "gymnasium-robotics") if versions.get(p)]),
        extra, force=force)
    remove_partial_dir(partial)
    return {"dataset_id": dataset_id, "path": str(path), "tries": int(tries), "kept": int(episodes),
            "success_rate": float(verdicts.mean()), "collection_seconds": t_collect, "chunks_reused": reused}
