"""TQC + HER ('future' goals) on HandManipulateBlockRotateZ-v1, with evaluation, checkpoints and exact resume.

Run folder (`--run-dir`, default `$DEXBENCH_HOME/block_expert`, else `~/.cache/dexbench/block_expert`):

    run.json                 what defines the run (config + hyperparameters, seed, eval protocol); a resume must match
    LATEST                   name of the newest complete checkpoint (written last, temp name + os.replace)
    ckpt_<steps>/            model.zip, replay_buffer.pkl, state.pkl (RNGs, env states, history), info.json
    eval.jsonl               one line per evaluation: steps, wall_s, success, n_episodes
    curve.jsonl              the learning curve: steps, wall_s, episodes, train success (last 100 episodes), fps
    best_actor.{safetensors,json}   the actor of the best evaluation so far
    actor.{safetensors,json}        the best actor whose evaluation reached --target (the expert candidate)

A checkpoint folder is written under a temporary name and renamed; older ones are removed after LATEST points to
the new one. Resume restores the model, optimisers, replay buffer, python/numpy/torch RNGs, the action-space RNG
and each training env's exact MuJoCo integration state, goal, RNG and wrapper counters, so a resumed run continues
the very episode it stopped in and is bit-identical to an uninterrupted one (same machine, same thread count).

A run folder without a checkpoint can start from a compact learner checkpoint instead (`learner=`, the CLI's
default results/block_expert/learner/; learner.py): everything but the replay buffer, which a warm-up of
`warmup_steps` policy steps without updates refills first; `save_learner=` writes one when the session ends.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from data_collection.block import env as benv
from data_collection.block.config import BlockTrainConfig
from data_collection.block.expert import export_actor
from data_collection.block.runs import (  # noqa: F401 (re-exported: the run folder's API)
    TrainError, _atomic_text, _jsonl, _rng_state, _set_rng_state, base_vec_env, default_run_dir, evaluate,
    latest_checkpoint, load_checkpoint, make_vec_env, save_checkpoint)
from data_collection.block.spec import ENV_ID, MAX_STEPS


def _identity(cfg: BlockTrainConfig, seed: int, eval_episodes: int) -> dict:
    return {"env_id": ENV_ID, "algorithm": "TQC (sb3-contrib) + HerReplayBuffer (SB3)", "config": cfg.name,
            "hyperparameters": {k: v for k, v in cfg.hyperparameters().items() if k != "torch_threads"}, "seed": seed, "eval_episodes": eval_episodes,
            "eval_seeds": f"0..{eval_episodes - 1} on a separate env, deterministic actions"}


# What a run started from another run's checkpoint (``init_from``) may change: optimisation settings only. The
# networks, the buffer, the environments and the RL problem (gamma, HER goals) must be the parent's.
FINETUNE_FIELDS = ("learning_rate", "batch_size", "tau", "gradient_steps")


def init_source(ckpt: Path, cfg: BlockTrainConfig, seed: int, eval_episodes: int) -> tuple[dict, dict]:
    """(identity entry, SB3 custom_objects) for starting ``cfg`` from another run's checkpoint folder."""
    ckpt = Path(ckpt)
    parent_run = ckpt.parent / "run.json"
    if not (ckpt / "state.pkl").is_file() or not (ckpt / "info.json").is_file() or not parent_run.is_file():
        raise TrainError(f"--init-from {ckpt}: not a complete checkpoint folder of a training run "
                         "(needs state.pkl and info.json, and run.json beside it)")
    parent = json.loads(parent_run.read_text())["identity"]
    mine = _identity(cfg, seed, eval_episodes)
    ph, mh = parent["hyperparameters"], mine["hyperparameters"]
    fixed = sorted(k for k in set(ph) | set(mh) if k not in FINETUNE_FIELDS + ("name",) and ph.get(k) != mh.get(k))
    if fixed or parent["env_id"] != mine["env_id"]:
        raise TrainError(f"--init-from {ckpt}: config {cfg.name} differs from the parent run ({parent['config']}) "
                         f"in {', '.join(fixed) or 'env_id'}; only {', '.join(FINETUNE_FIELDS)} may change")
    steps = int(json.loads((ckpt / "info.json").read_text())["steps"])
    changed = {k: mh[k] for k in FINETUNE_FIELDS if ph.get(k) != mh.get(k)}
    entry = {"checkpoint": f"{ckpt.parent.name}/{ckpt.name}", "steps": steps, "parent_config": parent["config"],
             "changed": changed}
    return entry, dict(changed)


def _round_up(x: int, m: int) -> int:
    return max(m, int(math.ceil(x / m)) * m)


def train(cfg: BlockTrainConfig, steps: int, run_dir=None, *, eval_every: int = 25_000, eval_episodes: int = 100,
          checkpoint_every: int = 25_000, log_every: int = 2_000, seed: int = 0, device: str = "auto",
          max_minutes: float | None = None, target: float = 0.9, stop_at_target: bool = False,
          progress: bool = True, argv: list[str] | None = None, init_from: Path | str | None = None,
          learner: Path | str | None = None, warmup_steps: int = 10_000,
          save_learner: Path | str | None = None) -> dict:
    """Train (or resume) the run in ``run_dir`` to ``steps`` env steps. Without a checkpoint there, it starts from
    ``init_from`` (another run's checkpoint), else from ``learner`` (a compact learner folder whose identity must
    match; ``warmup_steps`` policy steps refill the replay buffer first), else fresh. ``save_learner``: write the
    compact learner there when the session ends (steps, max_minutes or target)."""
    import torch

    from data_collection.block import learner as blearner

    run_dir = Path(run_dir) if run_dir is not None else default_run_dir()
    if cfg.learning_starts < MAX_STEPS * cfg.n_envs:
        raise TrainError(f"learning_starts {cfg.learning_starts} must be at least one episode "
                         f"({MAX_STEPS} steps x {cfg.n_envs} envs) so HER can sample")
    n = cfg.n_envs
    eval_every, checkpoint_every, log_every = (_round_up(v, n) for v in (eval_every, checkpoint_every, log_every))
    steps = _round_up(steps, n)
    identity = _identity(cfg, seed, eval_episodes)
    custom = None
    if init_from is not None:
        if Path(init_from).resolve().parent == run_dir.resolve():
            raise TrainError("--init-from must name a checkpoint of another run (use another --run-dir)")
        ck = Path(init_from)
        prev = json.loads((run_dir / "run.json").read_text()).get("identity", {}).get("init_from") \
            if (run_dir / "run.json").is_file() else None
        if prev and prev.get("checkpoint") == f"{ck.parent.name}/{ck.name}" and latest_checkpoint(run_dir):
            identity["init_from"] = prev  # resuming this run from its own checkpoint: the parent may be gone
        else:
            identity["init_from"], custom = init_source(ck, cfg, seed, eval_episodes)
    lmeta = lstate = None
    if learner is not None and init_from is not None:
        raise TrainError("give --init-from or --learner, not both")
    if learner is not None and latest_checkpoint(run_dir) is None:
        warmup_steps = _round_up(warmup_steps, n)
        if warmup_steps < blearner.min_warmup_steps(cfg):
            raise TrainError(f"--warmup-steps must be at least {blearner.min_warmup_steps(cfg)} (one episode per env: "
                             "HER samples finished episodes only)")
        lmeta, lstate = blearner.read_learner(learner)
        blearner.check_identity(lmeta, identity, learner)
        if lmeta["steps"] + warmup_steps >= steps:
            raise TrainError(f"--steps {steps}: the learner is at {lmeta['steps']} steps, + {warmup_steps} warm-up; "
                             "ask for more")
    run_dir.mkdir(parents=True, exist_ok=True)
    run_file = run_dir / "run.json"
    if run_file.is_file():
        old = json.loads(run_file.read_text())
        if old.get("identity") != identity:
            raise TrainError(f"{run_dir} holds a run with other settings ({old.get('identity', {}).get('config')}, "
                             f"seed {old.get('identity', {}).get('seed')}); use another --run-dir or remove it")
    else:
        _atomic_text(run_file, json.dumps({"identity": identity, "sources": cfg.sources}, indent=1, sort_keys=True))

    resolved = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                            ("cpu" if device == "auto" else device))
    if resolved.type == "cpu":
        torch.set_num_threads(cfg.torch_threads)
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)

    ckpt = latest_checkpoint(run_dir)
    if ckpt is not None:
        model, history = load_checkpoint(ckpt, cfg, str(resolved), custom)
        log(f"[block train] resumed from {ckpt.name} ({model.num_timesteps} steps, {history['wall_s']:.0f} s)")
    elif init_from is not None:
        model, parent_history = load_checkpoint(Path(init_from), cfg, str(resolved), custom)
        # steps and wall time carry on from the parent (the curve continues); evaluations and the best actor are
        # this run's own
        history = {"wall_s": parent_history["wall_s"], "evals": [], "curve": [], "best": None,
                   "init_from": identity["init_from"]}
        log(f"[block train] new run in {run_dir} from {identity['init_from']['checkpoint']} "
            f"({model.num_timesteps} steps), changing {identity['init_from']['changed']}")
    elif lstate is not None:
        model = blearner.build_model(cfg, seed, str(resolved))
        blearner.set_learner_state(model, lstate)
        history = lmeta["history"]
        log(f"[block train] new run folder {run_dir} from the learner {learner} ({model.num_timesteps} steps, "
            f"{history['wall_s']:.0f} s); warm-up of {warmup_steps} policy steps without updates")
    else:
        model = blearner.build_model(cfg, seed, str(resolved))
        history = {"wall_s": 0.0, "evals": [], "curve": [], "best": None}
        log(f"[block train] new run in {run_dir}: config {cfg.name}, {n} env(s), device {resolved}")
    _atomic_text(run_dir / "eval.jsonl", _jsonl(history["evals"]))
    _atomic_text(run_dir / "curve.jsonl", _jsonl(history["curve"]))

    eval_env = benv.make_env()
    t_session, steps_session0 = time.perf_counter(), model.num_timesteps
    wall0 = history["wall_s"]
    stopped = "steps"
    norm = model.get_vec_normalize_env()

    def predict(obs):
        return model.predict(norm.normalize_obs(obs) if norm is not None else obs, deterministic=True)[0]

    def curve_row() -> dict:
        now, elapsed = model.num_timesteps, time.perf_counter() - t_session
        history["wall_s"] = wall0 + elapsed
        succ = [float(x) for x in (model.ep_success_buffer or [])]
        return {"steps": now, "wall_s": round(history["wall_s"], 2), "episodes": int(model._episode_num),
                "train_success_last100": float(np.mean(succ)) if succ else None,
                "env_steps_per_s": round((now - steps_session0) / max(elapsed, 1e-9), 2)}

    def export_info(ev: dict) -> dict:
        return {"env_id": ENV_ID, "config": cfg.name, "hyperparameters": cfg.hyperparameters(),
                "hyperparameter_sources": cfg.sources, "seed": seed, "steps": int(model.num_timesteps),
                "wall_s": round(history["wall_s"], 1), "eval": ev, "versions": benv.versions(),
                "device": str(resolved), "run_dir": str(run_dir),
                "command_line": " ".join(argv) if argv else None}

    try:
        if lstate is not None:  # the replay buffer is empty: refill it with the current policy, no updates
            s0 = model.num_timesteps
            blearner.warm_up(model, warmup_steps)
            row = curve_row()
            history["warmup_steps"] = history.get("warmup_steps", 0) + warmup_steps
            history.setdefault("warmups", []).append(
                {"steps_before": s0, "steps": warmup_steps, "wall_s": row["wall_s"], "learner": str(learner),
                 "learner_weights_sha256": lmeta["weights_sha256"]})
            history["curve"].append({**row, "warmup_steps": warmup_steps})
            _atomic_text(run_dir / "curve.jsonl", _jsonl(history["curve"]))
            log(f"[block train] warm-up done at {row['steps']} steps; training continues")
        while model.num_timesteps < steps:
            now = model.num_timesteps
            nxt = min(steps, *(((now // k) + 1) * k for k in (eval_every, checkpoint_every, log_every)))
            model.learn(total_timesteps=nxt - now, reset_num_timesteps=False, progress_bar=False)
            now = model.num_timesteps
            elapsed = time.perf_counter() - t_session
            row = curve_row()
            sps = row["env_steps_per_s"]
            if now % log_every == 0 or now >= steps:
                history["curve"].append(row)
                _atomic_text(run_dir / "curve.jsonl", _jsonl(history["curve"]))
                log(f"[block train] {now}/{steps} steps, {sps:.1f} env-steps/s, episodes {row['episodes']}, "
                    f"train success {row['train_success_last100']}")
            if now % eval_every == 0 or now >= steps:
                t_ev = time.perf_counter()
                ev = evaluate(predict, eval_episodes, eval_env)
                ev.update(steps=now, wall_s=round(history["wall_s"], 2), eval_s=round(time.perf_counter() - t_ev, 1))
                history["evals"].append(ev)
                _atomic_text(run_dir / "eval.jsonl", _jsonl(history["evals"]))
                best = history["best"]
                if best is None or ev["success"] > best["success"]:
                    history["best"] = {"success": ev["success"], "steps": now}
                    export_actor(model, run_dir / "best_actor.safetensors", export_info(ev))
                    if ev["success"] >= target:
                        export_actor(model, run_dir / "actor.safetensors", export_info(ev))
                log(f"[block train] eval at {now} steps: success {ev['success']:.3f} over {eval_episodes} episodes "
                    f"(best {history['best']['success']:.3f} at {history['best']['steps']})")
                if stop_at_target and ev["success"] >= target:
                    stopped = "target"
            out_of_time = max_minutes is not None and elapsed >= max_minutes * 60
            if now % checkpoint_every == 0 or now >= steps or out_of_time or stopped == "target":
                save_checkpoint(model, run_dir, history)
            if out_of_time and now < steps:
                stopped = "max_minutes"
                log(f"[block train] --max-minutes reached at {now} steps; checkpointed, rerun the same command "
                    "to continue")
            if stopped != "steps":
                break
        if save_learner is not None:
            path = blearner.export_learner(model, history, identity, save_learner)
            log(f"[block train] wrote the learner {path.parent} ({blearner.export_bytes(path.parent) / 2**20:.1f} MB)")
    finally:
        eval_env.close()
        model.get_env().close()
    elapsed = time.perf_counter() - t_session
    return {"run_dir": str(run_dir), "steps": int(model.num_timesteps), "stopped": stopped,
            "wall_s": history["wall_s"], "session_s": elapsed,
            "session_env_steps_per_s": (model.num_timesteps - steps_session0) / max(elapsed, 1e-9),
            "evals": history["evals"], "best": history["best"], "model": model}
