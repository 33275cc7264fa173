"""Resumable, parallel rollouts of the DAPG expert, written as .npz chunks of whole episodes.

Episode i of a run is seeded `seed + i` (the env reset seed and the action-noise rng), so what an episode holds
does not depend on the number of workers, on the chunk size or on whether the run was interrupted and resumed.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import warnings
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from data_collection.adroit_specs import AdroitSpec, adroit_spec, env_state

CHUNK_FORMAT_VERSION = 2


def make_env(task: str, max_episode_steps: int | None = None):
    """gym.make of the task's Adroit env with the spec's episode length (pen: 100)."""
    import gymnasium as gym
    import gymnasium_robotics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym.register_envs(gymnasium_robotics)
    spec = adroit_spec(task)
    return gym.make(spec.env_id, max_episode_steps=max_episode_steps or spec.max_episode_steps)


DOOR_HINGE_OBS = 28  # the door hinge angle's index in the door observation


@dataclass(frozen=True)
class DoorHold:
    """Door episodes that stop short of the swing, a named data arm (not the paper's data): in a ``fraction`` of the
    episodes a goal is drawn uniformly from [goal_lo_deg, goal_hi_deg], and from the step where hinge +
    ``lead_steps`` x (its change over the last step) reaches goal - ``margin_deg`` the expert's last action is
    repeated to the end (the scripted hold that stopped 9-10 of 10 of the expert's mean-action doors within 10
    degrees of goals 40 and 60 in results/lean/README.md section 6; with sampled actions the 5 held doors of an
    8-episode check ended between 4 degrees short of their goal and 14 past it). The draws use their own
    generator, so the action noise of episode i is the plain set's until its hold starts."""

    fraction: float = 0.5
    goal_lo_deg: float = 25.0
    goal_hi_deg: float = 85.0
    lead_steps: float = 20.0
    margin_deg: float = 5.0

    def draw(self, seed: int) -> float | None:
        """The hold goal (radians) of the episode seeded `seed`, or None for a full swing."""
        rng = np.random.default_rng([seed, 7919])
        held = rng.random() < self.fraction
        goal = np.radians(rng.uniform(self.goal_lo_deg, self.goal_hi_deg))
        return float(goal) if held else None


@dataclass(frozen=True)
class RolloutConfig:
    task: str
    seed: int
    n_episodes: int
    deterministic: bool
    policy_sha256: str
    chunk_size: int = 50
    hold: DoorHold | None = None

    @property
    def spec(self) -> AdroitSpec:
        return adroit_spec(self.task)

    def identity(self) -> dict:
        """What chunk contents depend on (not n_episodes: chunks are named by their episode range)."""
        import mujoco

        d = asdict(self)
        d.pop("n_episodes")
        if d["hold"] is None:  # sets without holds keep the identity they had before holds existed
            d.pop("hold")
        d.update(max_episode_steps=self.spec.max_episode_steps, env_id=self.spec.env_id,
                 mujoco=mujoco.__version__, chunk_format=CHUNK_FORMAT_VERSION)
        return d

    def chunk_ranges(self) -> list[tuple[int, int]]:
        return [(s, min(s + self.chunk_size, self.n_episodes)) for s in range(0, self.n_episodes, self.chunk_size)]


def chunk_name(start: int, stop: int) -> str:
    return f"chunk_{start:07d}-{stop - 1:07d}.npz"


def rollout_episode(env, policy, spec: AdroitSpec, seed: int, deterministic: bool,
                    hold: DoorHold | None = None) -> dict[str, np.ndarray]:
    """One episode of `spec.max_episode_steps` steps. Actions are clipped to [-1,1] and stored as stepped. With
    `hold` (door only) the episode may stop the door short of its swing; its goal and first held step are returned
    (NaN and -1 for a full swing)."""
    rng = np.random.default_rng(seed)
    hold_goal = hold.draw(seed) if hold is not None else None
    hold_step, prev_hinge = -1, 0.0
    obs, _ = env.reset(seed=seed)
    T = spec.max_episode_steps
    observations = np.empty((T + 1, spec.obs_dim))
    actions = np.empty((T, spec.action_dim), dtype=np.float32)
    env_rewards = np.empty(T)
    success = np.zeros(T, dtype=bool)
    states = {k: [] for k in spec.state_keys}
    observations[0] = obs
    for k, v in env_state(env, spec).items():
        states[k].append(v)
    for t in range(T):
        if hold_goal is not None and hold_step < 0:
            hinge = float(obs[DOOR_HINGE_OBS])
            if t > 0 and hinge + hold.lead_steps * (hinge - prev_hinge) >= hold_goal - np.radians(hold.margin_deg):
                hold_step = t
            prev_hinge = hinge
        if hold_step < 0:
            raw = policy.mean_action(obs) if deterministic else policy.sample_action(obs, rng)
            action = np.clip(raw, -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        actions[t] = action
        observations[t + 1] = obs
        env_rewards[t] = reward
        success[t] = bool(info["success"])
        for k, v in env_state(env, spec).items():
            states[k].append(v)
        if terminated or (truncated and t != T - 1):
            raise RuntimeError(f"{spec.env_id} ended the episode at step {t + 1} of {T}")
    out = {"observations": observations, "actions": actions, "env_rewards": env_rewards, "success": success,
           # MuJoCo resets the simulation itself when it goes unstable (NaN/huge qacc): flag such episodes
           "unstable": np.bool_(_bad_qacc_count(env) > 0)}
    out.update({f"state/{k}": np.stack(v) for k, v in states.items()})
    if hold is not None:  # only then, so a plain set's chunks stay as they were
        out.update(hold_goal_deg=np.float64(np.nan if hold_goal is None else np.degrees(hold_goal)),
                   hold_step=np.int64(hold_step))
    return out


def _bad_qacc_count(env) -> int:
    import mujoco

    return int(env.unwrapped.data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number)


# ----- worker side -------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(task: str, policy) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER.update(env=make_env(task), policy=policy, spec=adroit_spec(task))


def _rollout_chunk(cfg: RolloutConfig, start: int, stop: int, out_dir: str) -> tuple[int, int, str]:
    env, policy, spec = _WORKER["env"], _WORKER["policy"], _WORKER["spec"]
    episodes = [rollout_episode(env, policy, spec, cfg.seed + i, cfg.deterministic, cfg.hold)
                for i in range(start, stop)]
    arrays = {key: np.stack([ep[key] for ep in episodes]) for key in episodes[0]}
    arrays["episode_seeds"] = np.arange(cfg.seed + start, cfg.seed + stop, dtype=np.int64)
    final = Path(out_dir) / chunk_name(start, stop)
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}.npz")  # hidden: never matches chunk_*.npz
    np.savez(tmp, **arrays)
    os.replace(tmp, final)
    return start, stop, str(final)


# ----- driver side -------------------------------------------------------------------------------------------


def load_chunk(path: str | os.PathLike, cfg: RolloutConfig, start: int, stop: int) -> dict[str, np.ndarray]:
    """Read and check one chunk; raises ValueError (or an I/O error) on anything inconsistent."""
    spec = cfg.spec
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    n, T = stop - start, spec.max_episode_steps
    expected = {"observations": (n, T + 1, spec.obs_dim), "actions": (n, T, spec.action_dim),
                "env_rewards": (n, T), "success": (n, T), "episode_seeds": (n,), "unstable": (n,)}
    for key, shape in expected.items():
        if key not in data or data[key].shape != shape:
            raise ValueError(f"{key}: {data[key].shape if key in data else 'missing'}, expected {shape}")
    for k in spec.state_keys:
        arr = data.get(f"state/{k}")
        if arr is None or arr.shape[:2] != (n, T + 1):
            raise ValueError(f"state/{k} missing or mis-shaped")
    if not np.array_equal(data["episode_seeds"], np.arange(cfg.seed + start, cfg.seed + stop)):
        raise ValueError("episode seeds do not match this run")
    return data


def prepare_partial_dir(partial_dir: Path, cfg: RolloutConfig) -> None:
    """Create the work folder; chunks from a run with another config (seed, policy, ...) are discarded."""
    partial_dir.mkdir(parents=True, exist_ok=True)
    cfg_file = partial_dir / "config.json"
    identity = cfg.identity()
    if cfg_file.exists():
        try:
            old = json.loads(cfg_file.read_text())
        except (OSError, ValueError):
            old = None
        if old != identity:
            stale = sorted(partial_dir.glob("chunk_*.npz"))
            if stale:
                print(f"note: {partial_dir} holds {len(stale)} chunks of another configuration; discarding them",
                      file=sys.stderr)
            for p in stale:
                p.unlink()
    tmp = cfg_file.with_name("config.json.tmp")
    tmp.write_text(json.dumps(identity, indent=1, sort_keys=True))
    os.replace(tmp, cfg_file)
    for leftover in partial_dir.glob(".chunk_*.tmp*"):  # half-written chunks of a killed run
        if leftover.is_file():
            leftover.unlink()


def collect_chunks(cfg: RolloutConfig, policy, partial_dir: str | os.PathLike, workers: int = 1,
                   progress: bool = True, only: list[int] | None = None) -> dict:
    """Make sure every chunk of `cfg` exists in `partial_dir` (reusing valid ones). `only`: chunk indices to do.

    Returns {"paths": [...in episode order...], "reused": n, "generated": n, "regenerated": [names]}.
    """
    from tqdm import tqdm

    partial_dir = Path(partial_dir)
    prepare_partial_dir(partial_dir, cfg)
    ranges = cfg.chunk_ranges()
    wanted = range(len(ranges)) if only is None else only
    todo, reused, regenerated = [], 0, []
    for idx in wanted:
        start, stop = ranges[idx]
        path = partial_dir / chunk_name(start, stop)
        if path.exists():
            try:
                load_chunk(path, cfg, start, stop)
                reused += 1
                continue
            except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
                print(f"warning: chunk {path} failed to load ({type(exc).__name__}: {exc}); regenerating it",
                      file=sys.stderr)
                regenerated.append(path.name)
                path.unlink()
        todo.append((start, stop))
    total = sum(ranges[i][1] - ranges[i][0] for i in wanted)
    done_eps = total - sum(b - a for a, b in todo)
    bar = tqdm(total=total, initial=done_eps, unit="ep", desc=f"{cfg.task} dapg", disable=not progress,
               dynamic_ncols=True)
    try:
        if todo and workers <= 1:
            _init_worker(cfg.task, policy)
            for start, stop in todo:
                _rollout_chunk(cfg, start, stop, str(partial_dir))
                bar.update(stop - start)
        elif todo:
            ctx = get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(cfg.task, policy)) as pool:
                futures = [pool.submit(_rollout_chunk, cfg, a, b, str(partial_dir)) for a, b in todo]
                for fut in as_completed(futures):
                    start, stop, _ = fut.result()
                    bar.update(stop - start)
    finally:
        bar.close()
    paths = [partial_dir / chunk_name(*ranges[i]) for i in wanted]
    return {"paths": paths, "reused": reused, "generated": len(todo), "regenerated": regenerated}


def remove_partial_dir(partial_dir: str | os.PathLike) -> None:
    """Remove the work folder of a finished dataset, and its parents up to `.partial` once they are empty."""
    partial_dir = Path(partial_dir)
    shutil.rmtree(partial_dir, ignore_errors=True)
    parent = partial_dir.parent
    while parent.name and parent.parent != parent:
        try:
            parent.rmdir()  # only succeeds when empty
        except OSError:
            break
        if parent.name == ".partial":
            break
        parent = parent.parent
