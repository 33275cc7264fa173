"""The compact learner checkpoint: what a TQC+HER block learner needs to continue, small enough to commit.

A run folder's checkpoint (train.py) holds a 0.6 GB replay buffer and pickles; it lives on the local disk, which
is not kept between work sessions. This format keeps everything but the replay buffer, as safetensors + JSON (no
pickle), at most 12 MB for the `fast` config (about 7 MB of it the networks and their Adam moments):

    learner.safetensors   every array: policy weights (actor.*, critic.*, critic_target.*), log_ent_coef, the
                          three Adam states' tensors (moments, step counts), the torch and numpy RNG states, each
                          training env's MuJoCo integration state and goal, the last observation (and VecNormalize's
                          running statistics when the config normalises observations)
    learner.json          `format`, `weights_sha256` (checked on load), the run `identity` (config name and
                          hyperparameters, seed, eval protocol; what a resume must match), the `history` (wall_s,
                          evals, curve, best, warm-ups) and `state`: the rest of the learner (step counters
                          num_timesteps / _n_updates / _episode_num, Adam param groups, python RNG, action-space and
                          env RNGs, TimeLimit and Monitor counters, the last-100-episode statistics), where each
                          array is a reference {"__array__": name} into the weights file ({"__tensor__": name} for
                          a torch tensor, {"__tuple__": [...]} and {"__dict__": [[key, value], ...]} keep tuples and
                          integer-keyed dicts exact)

The weights file is written first (temporary name + os.replace), the JSON last, after the old JSON is removed: a
folder with a learner.json is a complete export, one with only learner.safetensors an interrupted one.

Resume (`train` with no checkpoint in its run folder; `--learner DIR`, default results/block_expert/learner/,
`--no-learner` starts fresh): the learner's identity must match the config (else an error lists what differs),
every weight, optimiser, counter, RNG and env state is restored, and the env continues the episode it was in. The
replay buffer starts empty, so `warm_up` refills it with `--warmup-steps` (default 10000) env steps of the current
stochastic policy, as SB3 collects them (uniform random actions only while num_timesteps < learning_starts), with
no gradient update. They are real env interaction: they count in num_timesteps (the step axis of the curve and the
evaluations is env steps taken), in `history["warmup_steps"]` and `history["warmups"]`, and in a curve row with
`warmup_steps`. After that, training continues as before (reset_num_timesteps=False).

    python -m data_collection.block export-learner --run-dir DIR [--out results/block_expert/learner]
    python -m data_collection.block train --config fast --run-dir DIR [--learner DIR | --no-learner] \
        [--warmup-steps 10000] [--save-learner results/block_expert/learner]
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections import deque
from pathlib import Path

import numpy as np

from data_collection.block import env as benv
from data_collection.block.config import BlockTrainConfig, get_config
from data_collection.block.runs import (TrainError, _atomic_text, _rng_state, _set_rng_state, base_vec_env,
                                        latest_checkpoint, load_checkpoint, make_vec_env,
                                        quiet_logger)
from data_collection.block.spec import MAX_STEPS

FORMAT = "dexbench-block-learner-v1"
WEIGHTS, META = "learner.safetensors", "learner.json"
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "results" / "block_expert" / "learner"
MAX_BYTES = 12 * 2**20  # the commit budget (weights + JSON)


class LearnerError(TrainError):
    """A missing, incomplete, corrupt or mismatching learner checkpoint."""


# ----- arrays to the weights file, the rest to JSON --------------------------------------------------------------
def _encode(x, name: str, arrays: dict):
    import torch

    if isinstance(x, torch.Tensor):
        arrays[name] = x.detach().cpu().contiguous().numpy().copy()
        return {"__tensor__": name}
    if isinstance(x, np.ndarray):
        arrays[name] = np.ascontiguousarray(x).copy()
        return {"__array__": name}
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple):
        return {"__tuple__": [_encode(v, f"{name}.{i}", arrays) for i, v in enumerate(x)]}
    if isinstance(x, (list, deque)):
        return [_encode(v, f"{name}.{i}", arrays) for i, v in enumerate(x)]
    if isinstance(x, dict):
        if all(isinstance(k, str) for k in x):
            return {k: _encode(v, f"{name}.{k}", arrays) for k, v in x.items()}
        return {"__dict__": [[k, _encode(v, f"{name}.{k}", arrays)] for k, v in x.items()]}
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"{name}: cannot store {type(x).__name__} in a learner checkpoint")


def _decode(x, arrays: dict):
    import torch

    if isinstance(x, list):
        return [_decode(v, arrays) for v in x]
    if not isinstance(x, dict):
        return x
    if "__tensor__" in x:
        return torch.from_numpy(arrays[x["__tensor__"]].copy())
    if "__array__" in x:
        return arrays[x["__array__"]].copy()
    if "__tuple__" in x:
        return tuple(_decode(v, arrays) for v in x["__tuple__"])
    if "__dict__" in x:
        return {k: _decode(v, arrays) for k, v in x["__dict__"]}
    return {k: _decode(v, arrays) for k, v in x.items()}


def _refs(x) -> set:
    if isinstance(x, list):
        return set().union(*map(_refs, x)) if x else set()
    if not isinstance(x, dict):
        return set()
    if "__tensor__" in x or "__array__" in x:
        return {x.get("__tensor__", x.get("__array__"))}
    return _refs(list(x.values()))


# ----- the learner's state ---------------------------------------------------------------------------------------
def learner_state(model) -> dict:
    """Everything but the replay buffer that the next learn() step depends on (python objects and arrays)."""
    state = {
        "counters": {"num_timesteps": int(model.num_timesteps), "_n_updates": int(model._n_updates),
                     "_episode_num": int(model._episode_num),
                     "_current_progress_remaining": float(model._current_progress_remaining)},
        "policy": model.policy.state_dict(),
        "log_ent_coef": model.log_ent_coef,
        "optimizers": {"actor": model.actor.optimizer.state_dict(), "critic": model.critic.optimizer.state_dict(),
                       "ent_coef": None if model.ent_coef_optimizer is None else model.ent_coef_optimizer.state_dict()},
        "rng": _rng_state(model),
        "envs": [benv.full_env_state(e) for e in base_vec_env(model.get_env()).envs],
        "last_obs": model._last_obs, "last_episode_starts": model._last_episode_starts,
        "ep_info_buffer": list(model.ep_info_buffer or []), "ep_success_buffer": list(model.ep_success_buffer or []),
        "vec_normalize": None,
    }
    norm = model.get_vec_normalize_env()
    if norm is not None:
        state["vec_normalize"] = {
            "obs_rms": {k: {"mean": r.mean, "var": r.var, "count": float(r.count)} for k, r in norm.obs_rms.items()},
            "old_obs": norm.old_obs, "old_reward": norm.old_reward, "last_original_obs": model._last_original_obs}
    return state


def set_learner_state(model, state: dict) -> None:
    import torch

    c = state["counters"]
    model.num_timesteps, model._n_updates, model._episode_num = c["num_timesteps"], c["_n_updates"], c["_episode_num"]
    model._current_progress_remaining = c["_current_progress_remaining"]
    model.policy.load_state_dict(state["policy"])
    if (model.log_ent_coef is None) != (state["log_ent_coef"] is None):
        raise LearnerError("the learner and the config disagree on a learned entropy coefficient")
    if model.log_ent_coef is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(state["log_ent_coef"])
        model.ent_coef_optimizer.load_state_dict(state["optimizers"]["ent_coef"])
    model.actor.optimizer.load_state_dict(state["optimizers"]["actor"])
    model.critic.optimizer.load_state_dict(state["optimizers"]["critic"])
    base = base_vec_env(model.get_env())
    if len(base.envs) != len(state["envs"]):
        raise LearnerError(f"the learner has {len(state['envs'])} training envs, the config {len(base.envs)}")
    for e, s in zip(base.envs, state["envs"]):
        benv.set_full_env_state(e, s)
    base._reset_seeds()  # TQC(seed=...) seeded the vec env's next reset; the restored env RNGs carry on instead
    norm = model.get_vec_normalize_env()
    if (norm is None) != (state["vec_normalize"] is None):
        raise LearnerError("the learner and the config disagree on observation normalisation")
    if norm is not None:
        vn = state["vec_normalize"]
        for k, r in vn["obs_rms"].items():
            norm.obs_rms[k].mean, norm.obs_rms[k].var, norm.obs_rms[k].count = r["mean"], r["var"], r["count"]
        norm.old_obs, norm.old_reward = vn["old_obs"], vn["old_reward"]
        model._last_original_obs = vn["last_original_obs"]
    model._last_obs, model._last_episode_starts = state["last_obs"], state["last_episode_starts"]
    model.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(state["ep_success_buffer"], maxlen=model._stats_window_size)
    _set_rng_state(model, state["rng"])


# ----- files -----------------------------------------------------------------------------------------------------
def export_learner(model, history: dict, identity: dict, out_dir=DEFAULT_DIR) -> Path:
    """Write <out_dir>/learner.safetensors, then <out_dir>/learner.json (last); returns the JSON's path."""
    from safetensors.numpy import save

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict = {}
    state = _encode(learner_state(model), "state", arrays)
    blob = save(arrays)
    meta = {"format": FORMAT, "weights_file": WEIGHTS, "weights_sha256": hashlib.sha256(blob).hexdigest(),
            "weights_bytes": len(blob), "steps": int(model.num_timesteps), "identity": identity,
            "history": json.loads(json.dumps(history)), "state": state, "versions": benv.versions(),
            "exported_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    text = json.dumps(meta, indent=1, sort_keys=True) + "\n"
    (out_dir / META).unlink(missing_ok=True)  # from here until the new JSON lands, the folder reads as incomplete
    tmp = out_dir / f".{WEIGHTS}.tmp{os.getpid()}"
    tmp.write_bytes(blob)
    os.replace(tmp, out_dir / WEIGHTS)
    _atomic_text(out_dir / META, text)
    return out_dir / META


def read_learner(learner_dir) -> tuple[dict, dict]:
    """(meta without 'state', decoded state); LearnerError naming the file when anything is missing or corrupt."""
    from safetensors.numpy import load

    d = Path(learner_dir)
    meta_file, weights = d / META, d / WEIGHTS
    if not meta_file.is_file():
        raise LearnerError(f"{meta_file} is missing: " + ("an incomplete export (export it again)" if
                                                          weights.is_file() else "no learner checkpoint there"))
    try:
        meta = json.loads(meta_file.read_text())
    except ValueError as e:
        raise LearnerError(f"{meta_file}: not valid JSON ({e})") from None
    if meta.get("format") != FORMAT:
        raise LearnerError(f"{meta_file}: not a {FORMAT} file (format {meta.get('format')!r})")
    if not weights.is_file():
        raise LearnerError(f"{weights} is missing (its {META} is there)")
    blob = weights.read_bytes()
    sha = hashlib.sha256(blob).hexdigest()
    if sha != meta.get("weights_sha256"):
        raise LearnerError(f"{weights}: sha256 {sha[:12]}... does not match {meta_file} "
                           f"({str(meta.get('weights_sha256'))[:12]}...): the weights file is corrupt, truncated "
                           "or from another export")
    try:
        arrays = load(blob)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise LearnerError(f"{weights}: not a readable safetensors file ({e})") from None
    missing = _refs(meta["state"]) - set(arrays)
    if missing:
        raise LearnerError(f"{weights}: lacks {len(missing)} arrays named in {meta_file}, e.g. {sorted(missing)[0]}")
    state = _decode(meta.pop("state"), arrays)
    return meta, state


def _flat(d, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else k))
    return out


def identity_differences(learner_identity: dict, identity: dict) -> list[str]:
    """What differs between two run identities (their init_from provenance aside), as 'key: learner X, run Y'."""
    a = _flat({k: v for k, v in learner_identity.items() if k != "init_from"})
    b = _flat({k: v for k, v in identity.items() if k != "init_from"})
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return [f"{k}: learner {a.get(k)!r}, this run {b.get(k)!r}" for k in keys]


def check_identity(meta: dict, identity: dict, learner_dir) -> None:
    diff = identity_differences(meta["identity"], identity)
    if diff:
        raise LearnerError(f"{Path(learner_dir) / META} was trained with other settings than this run: "
                           f"{'; '.join(diff)}. Use --config/--seed/--eval-episodes that match, --learner DIR for "
                           "another learner, or --no-learner to start fresh")


def build_model(cfg: BlockTrainConfig, seed: int, device: str = "cpu"):
    from sb3_contrib import TQC

    model = TQC("MultiInputPolicy", make_vec_env(cfg), seed=seed, device=device, verbose=0, **cfg.sb3_kwargs())
    return quiet_logger(model)


def load_learner(learner_dir, cfg: BlockTrainConfig, device: str = "cpu", identity: dict | None = None):
    """(model with an empty replay buffer, history, meta); with `identity`, the learner must match it."""
    meta, state = read_learner(learner_dir)
    if identity is not None:
        check_identity(meta, identity, learner_dir)
    model = build_model(cfg, int(meta["identity"]["seed"]), device)
    set_learner_state(model, state)
    return model, meta["history"], meta


def min_warmup_steps(cfg: BlockTrainConfig) -> int:
    """HER samples only finished episodes: every env must end one (the first may be the rest of an episode)."""
    return MAX_STEPS * cfg.n_envs


def warm_up(model, n_steps: int) -> None:
    """Refill the replay buffer with n_steps env steps of the current stochastic policy, without gradient updates.

    SB3's learn() skips the update when gradient_steps is 0 (and only then): actions are chosen, the buffer, the
    step/episode counters and the RNGs move on exactly as in training."""
    gradient_steps = model.gradient_steps
    model.gradient_steps = 0
    try:
        model.learn(total_timesteps=n_steps, reset_num_timesteps=False, progress_bar=False)
    finally:
        model.gradient_steps = gradient_steps


def default_learner() -> Path | None:
    """The committed learner folder when it holds anything (an incomplete one then fails loudly), else None."""
    return DEFAULT_DIR if (DEFAULT_DIR / META).exists() or (DEFAULT_DIR / WEIGHTS).exists() else None


def export_run(run_dir, out_dir=DEFAULT_DIR) -> Path:
    """Export the latest checkpoint of a training run folder (loaded with its replay buffer, which is dropped)."""
    run_dir = Path(run_dir)
    run_file = run_dir / "run.json"
    if not run_file.is_file():
        raise LearnerError(f"{run_file} is missing: not a block training run folder")
    identity = json.loads(run_file.read_text())["identity"]
    try:
        cfg = get_config(identity["config"])
    except KeyError as e:
        raise LearnerError(str(e.args[0])) from None
    mine = {k: v for k, v in cfg.hyperparameters().items() if k != "torch_threads"}
    if mine != identity["hyperparameters"]:
        diff = sorted(k for k in set(mine) | set(identity["hyperparameters"])
                      if mine.get(k) != identity["hyperparameters"].get(k))
        raise LearnerError(f"{run_file}: config {cfg.name} in config.py no longer matches the run ({', '.join(diff)})")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise LearnerError(f"{run_dir} has no checkpoint (no LATEST)")
    model, history = load_checkpoint(ckpt, cfg, "cpu")
    try:
        return export_learner(model, history, identity, out_dir)
    finally:
        model.get_env().close()


def export_bytes(learner_dir) -> int:
    d = Path(learner_dir)
    return (d / WEIGHTS).stat().st_size + (d / META).stat().st_size

