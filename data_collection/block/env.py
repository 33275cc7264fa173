"""The block env, its MuJoCo state (to replay recorded episodes and to resume training exactly) and versions."""
from __future__ import annotations

import warnings

import numpy as np

from data_collection.block.spec import ENV_ID, MAX_STEPS
from methods.provenance import package_versions

# Per-step state recorded in datasets: what FACTS.md says reproduces a Shadow Hand trajectory (to ~1e-13).
REPLAY_KEYS = ("qpos", "qvel", "time", "ctrl", "goal")


def make_env(**kwargs):
    """gym.make of HandManipulateBlockRotateZ-v1 (sparse reward, 100 steps)."""
    import gymnasium as gym

    from data_collection._quiet import import_gymnasium_robotics

    gymnasium_robotics = import_gymnasium_robotics()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym.register_envs(gymnasium_robotics)
    return gym.make(ENV_ID, max_episode_steps=MAX_STEPS, **kwargs)


def replay_state(env) -> dict[str, np.ndarray]:
    u = env.unwrapped
    d = u.data
    return {"qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "time": np.array([d.time]), "ctrl": d.ctrl.copy(),
            "goal": np.asarray(u.goal, dtype=np.float64).copy()}


def set_replay_state(env, state) -> dict:
    """Restore a recorded `replay_state` row (qpos, qvel, time, ctrl, goal) + mj_forward; returns the observation."""
    import mujoco

    oe = _find_wrapper(env, "OrderEnforcing")
    if oe is not None and not oe._has_reset:
        env.reset()
    u = env.unwrapped
    d = u.data
    d.qpos[:] = np.asarray(state["qpos"])
    d.qvel[:] = np.asarray(state["qvel"])
    d.time = float(np.asarray(state["time"]).reshape(-1)[0])
    d.ctrl[:] = np.asarray(state["ctrl"])
    if d.act.size:
        d.act[:] = 0.0
    u.goal = np.asarray(state["goal"], dtype=np.float64).copy()
    mujoco.mj_forward(u.model, d)
    return u._get_obs()


# ----- exact env state for training checkpoints ----------------------------------------------------------------
def _physics_spec():
    import mujoco

    return mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, warmstart, ctrl, mocap, time, ...: bit-exact


def _find_wrapper(env, cls_name: str):
    e = env
    while e is not None:
        if type(e).__name__ == cls_name:
            return e
        e = getattr(e, "env", None)
    return None


def full_env_state(env) -> dict:
    """Everything a training env carries across steps: MuJoCo integration state, goal, RNG, wrapper counters."""
    import mujoco

    u = env.unwrapped
    spec = _physics_spec()
    phys = np.empty(mujoco.mj_stateSize(u.model, spec))
    mujoco.mj_getState(u.model, u.data, phys, spec)
    out = {"physics": phys, "goal": np.asarray(u.goal).copy(),
           "np_random": u.np_random.bit_generator.state, "np_random_seed": getattr(u, "_np_random_seed", None)}
    tl = _find_wrapper(env, "TimeLimit")
    if tl is not None:
        out["elapsed_steps"] = tl._elapsed_steps
    mon = _find_wrapper(env, "Monitor")
    if mon is not None:
        out["monitor"] = {"rewards": list(mon.rewards), "needs_reset": mon.needs_reset,
                          "episode_returns": list(mon.episode_returns), "episode_lengths": list(mon.episode_lengths),
                          "episode_times": list(mon.episode_times), "total_steps": mon.total_steps}
    return out


def set_full_env_state(env, state: dict) -> None:
    import mujoco

    u = env.unwrapped
    spec = _physics_spec()
    mujoco.mj_setState(u.model, u.data, np.asarray(state["physics"]), spec)
    u.goal = np.asarray(state["goal"]).copy()
    mujoco.mj_forward(u.model, u.data)
    u.np_random.bit_generator.state = state["np_random"]
    if state.get("np_random_seed") is not None:
        u._np_random_seed = state["np_random_seed"]
    tl = _find_wrapper(env, "TimeLimit")
    if tl is not None and "elapsed_steps" in state:
        tl._elapsed_steps = state["elapsed_steps"]
    pc = _find_wrapper(env, "PassiveEnvChecker")
    if pc is not None:  # its one-off checks ran in the original process; skip them (they need the previous step)
        pc.checked_reset = pc.checked_step = True
        if hasattr(pc, "checked_data_reuse"):
            pc.checked_data_reuse = True
    oe = _find_wrapper(env, "OrderEnforcing")
    if oe is not None:
        oe._has_reset = True
    mon = _find_wrapper(env, "Monitor")
    if mon is not None and "monitor" in state:
        m = state["monitor"]
        mon.rewards, mon.needs_reset = list(m["rewards"]), m["needs_reset"]
        mon.episode_returns, mon.episode_lengths = list(m["episode_returns"]), list(m["episode_lengths"])
        mon.episode_times, mon.total_steps = list(m["episode_times"]), m["total_steps"]


def versions() -> dict:
    return package_versions(("mujoco", "gymnasium", "gymnasium-robotics", "minari", "numpy", "torch", "h5py",
                             "stable-baselines3", "sb3-contrib", "safetensors"), missing_as_none=True)
