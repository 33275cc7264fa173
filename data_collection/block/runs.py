"""A block training run's folder (layout in `data_collection.block.train`): its checkpoints, written atomically and
read back with every RNG and env state, the vectorised env they belong to, and the evaluation protocol. Shared by
the trainer (`train.py`) and the compact learner checkpoint (`learner.py`), which imports nothing of the trainer.
"""
from __future__ import annotations

import json
import os
import pickle
import random
import shutil
from pathlib import Path

import numpy as np

from data_collection.block import env as benv
from data_collection.block.config import BlockTrainConfig
from data_collection.block.spec import MAX_STEPS, rotated_at_final_step


class TrainError(RuntimeError):
    """A user-facing training problem (incompatible run folder, bad settings)."""


def default_run_dir() -> Path:
    from methods.provenance import dexbench_home

    return dexbench_home() / "block_expert"


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _jsonl(rows: list[dict]) -> str:
    return "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)


def make_vec_env(cfg: BlockTrainConfig):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    vec = DummyVecEnv([lambda: Monitor(benv.make_env()) for _ in range(cfg.n_envs)])
    if cfg.normalize_obs:  # SB3 stores raw observations in the replay buffer and normalises them when sampling
        vec = VecNormalize(vec, norm_obs=True, norm_reward=False, clip_obs=cfg.clip_obs, gamma=cfg.gamma)
    return vec


def base_vec_env(vec):
    """The DummyVecEnv under an optional VecNormalize."""
    return getattr(vec, "venv", vec)


# ----- evaluation ------------------------------------------------------------------------------------------------
def evaluate(predict, n_episodes: int, env=None, seed0: int = 0) -> dict:
    """Deterministic success on episodes seeded seed0 .. seed0+n-1 (the task's rule: is_success at the final step)."""
    own = env is None
    env = env or benv.make_env()
    wins, flag_mismatch = [], 0
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed0 + i)
            for _ in range(MAX_STEPS):
                obs, _, terminated, truncated, info = env.step(predict(obs))
                if terminated or truncated:
                    break
            ok = rotated_at_final_step(obs["achieved_goal"], obs["desired_goal"][3:7])
            flag_mismatch += int(ok != bool(info["is_success"]))
            wins.append(bool(ok))
    finally:
        if own:
            env.close()
    return {"success": float(np.mean(wins)), "n_episodes": n_episodes, "seeds": [seed0, seed0 + n_episodes - 1],
            "n_success": int(sum(wins)), "rule_vs_info_flag_mismatches": flag_mismatch}


# ----- checkpoints -----------------------------------------------------------------------------------------------
def _rng_state(model) -> dict:
    import torch

    from methods.rng import cuda_rng_states

    out = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
           "action_space": model.action_space.np_random.bit_generator.state}
    cuda = cuda_rng_states()
    if cuda is not None:
        out["torch_cuda"] = cuda
    return out


def _set_rng_state(model, s: dict) -> None:
    import torch

    from methods.rng import restore_cuda_rng_states

    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    restore_cuda_rng_states(s.get("torch_cuda"))
    model.action_space.np_random.bit_generator.state = s["action_space"]


def save_checkpoint(model, run_dir: Path, history: dict) -> Path:
    steps = int(model.num_timesteps)
    name = f"ckpt_{steps:09d}"
    final, tmp = run_dir / name, run_dir / f".tmp_{name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    model.save_replay_buffer(tmp / "replay_buffer.pkl")
    state = {"steps": steps, "rng": _rng_state(model), "history": history,
             "envs": [benv.full_env_state(e) for e in base_vec_env(model.get_env()).envs],
             "last_obs": model._last_obs, "last_episode_starts": model._last_episode_starts,
             "episode_num": model._episode_num,
             "ep_info_buffer": list(model.ep_info_buffer or []), "ep_success_buffer": list(model.ep_success_buffer or [])}
    norm = model.get_vec_normalize_env()
    if norm is not None:
        state["vec_normalize"] = {"obs_rms": norm.obs_rms, "old_obs": norm.old_obs, "old_reward": norm.old_reward,
                                  "last_original_obs": model._last_original_obs}
    with open(tmp / "state.pkl", "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
    (tmp / "info.json").write_text(json.dumps({"steps": steps, "wall_s": history["wall_s"],
                                               "evals": history["evals"]}, indent=1))
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    _atomic_text(run_dir / "LATEST", name + "\n")
    for old in run_dir.glob("ckpt_*"):
        if old.name != name and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    latest = run_dir / "LATEST"
    if not latest.is_file():
        return None
    path = run_dir / latest.read_text().strip()
    if not (path / "state.pkl").is_file():
        raise TrainError(f"{latest} points to {path}, which is incomplete; remove LATEST to start over")
    return path


def quiet_logger(model):
    """Give the model a logger that writes nothing: SB3's own default, made at every learn() call, also leaves an
    empty SB3-<time> folder in the temp directory each time."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def load_checkpoint(path: Path, cfg: BlockTrainConfig, device: str, custom_objects: dict | None = None):
    from collections import deque

    from sb3_contrib import TQC

    vec_env = make_vec_env(cfg)
    model = TQC.load(path / "model.zip", env=vec_env, device=device, force_reset=False,
                     custom_objects=custom_objects)
    quiet_logger(model)
    model.load_replay_buffer(path / "replay_buffer.pkl", truncate_last_traj=False)  # we continue the episode
    with open(path / "state.pkl", "rb") as f:
        state = pickle.load(f)
    base = base_vec_env(vec_env)
    for e, s in zip(base.envs, state["envs"]):
        benv.set_full_env_state(e, s)
    base._reset_seeds()  # load() re-seeded the vec env; the restored env RNGs carry on instead
    norm = model.get_vec_normalize_env()
    if (norm is None) != ("vec_normalize" not in state):
        raise TrainError(f"{path}: checkpoint and config disagree on observation normalisation")
    if norm is not None:
        vn = state["vec_normalize"]
        norm.obs_rms, norm.old_obs, norm.old_reward = vn["obs_rms"], vn["old_obs"], vn["old_reward"]
        model._last_original_obs = vn["last_original_obs"]
    model._last_obs = state["last_obs"]
    model._last_episode_starts = state["last_episode_starts"]
    model._episode_num = state["episode_num"]
    model.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(state["ep_success_buffer"], maxlen=model._stats_window_size)
    _set_rng_state(model, state["rng"])
    if model.num_timesteps != state["steps"]:
        raise TrainError(f"{path}: model at {model.num_timesteps} steps, state at {state['steps']}")
    return model, state["history"]


# ----- the run ---------------------------------------------------------------------------------------------------
