"""The 25 door teleoperation demos of hand_dapg, rebuilt into Minari-shaped episodes by open-loop replay.

The demos' stored initial qpos is all zeros and does not match observations[0], so the start state is rebuilt
from observations[0] (door layout, FACTS.md section 2): qpos[1:28] = obs[0:27], qpos[28] (hinge) = obs[28],
qpos[29] (latch) = obs[27]; qvel = 0; door_body_pos is the stored one (it equals the handle position minus the
handle's fixed offset from the door body, which is checked). qpos[0], the unobserved forward slide ARTz, is
solved so the palm position obs[29:32] matches: the palm moves linearly along the slide axis.
"""
from __future__ import annotations

import numpy as np

from data_collection.adroit_specs import adroit_spec, env_state
from data_collection.rollout import make_env

DOOR_SUCCESS_HINGE = 1.35  # rad; the env's per-step success flag


def _start_state(obs0: np.ndarray, artz: float, door_body_pos: np.ndarray) -> dict[str, np.ndarray]:
    qpos = np.zeros(30)
    qpos[0] = artz
    qpos[1:28] = obs0[0:27]
    qpos[28] = obs0[28]
    qpos[29] = obs0[27]
    return {"qpos": qpos, "qvel": np.zeros(30), "door_body_pos": np.asarray(door_body_pos, dtype=np.float64)}


def _handle_offset(env) -> np.ndarray:
    """Handle site position minus door body position, with hinge and latch at 0 (measured by a reset)."""
    obs, _ = env.reset(seed=0)
    return obs[32:35] - env.unwrapped.get_env_state()["door_body_pos"]


def rebuild_start_state(env, obs0: np.ndarray, stored_door_body_pos: np.ndarray | None = None,
                        handle_offset: np.ndarray | None = None) -> tuple[dict, float]:
    """Start state matching obs0; returns (state, max abs error of the reset observation vs obs0)."""
    offset = _handle_offset(env) if handle_offset is None else handle_offset
    door_body_pos = obs0[32:35] - offset  # valid when hinge and latch are 0, as at every demo start
    if abs(obs0[27]) > 1e-6 or abs(obs0[28]) > 1e-6:
        door_body_pos = np.asarray(stored_door_body_pos, dtype=np.float64)

    def palm(artz):
        obs, _ = env.reset(seed=0, options={"initial_state_dict": _start_state(obs0, artz, door_body_pos)})
        return obs[29:32]

    p0, p1 = palm(0.0), palm(0.1)
    axis = (p1 - p0) / 0.1
    artz = float(axis @ (obs0[29:32] - p0) / (axis @ axis))
    state = _start_state(obs0, artz, door_body_pos)
    obs, _ = env.reset(seed=0, options={"initial_state_dict": state})
    return state, float(np.max(np.abs(obs - obs0)))


def replay_demo(env, demo: dict, handle_offset: np.ndarray | None = None) -> dict:
    """Open-loop replay of one demo's recorded actions from its rebuilt start state."""
    spec = adroit_spec("door")
    rec_obs = np.asarray(demo["observations"], dtype=np.float64)
    actions = np.clip(np.asarray(demo["actions"], dtype=np.float64), -1.0, 1.0).astype(np.float32)
    state, start_err = rebuild_start_state(env, rec_obs[0], demo.get("init_state_dict", {}).get("door_body_pos"),
                                           handle_offset)
    obs, _ = env.reset(seed=0, options={"initial_state_dict": state})
    T = len(actions)
    replay_obs = np.empty((T + 1, spec.obs_dim))
    replay_obs[0] = obs
    env_rewards = np.empty(T)
    replay_success = np.zeros(T, dtype=bool)
    states = {k: [v] for k, v in env_state(env, spec).items()}
    for t in range(T):
        obs, reward, _, _, info = env.step(actions[t])
        replay_obs[t + 1] = obs
        env_rewards[t] = reward
        replay_success[t] = bool(info["success"])
        for k, v in env_state(env, spec).items():
            states[k].append(v)
    return {
        "start_state": state, "start_error": start_err, "actions": actions,
        "n_clipped_action_entries": int(np.sum(np.abs(np.asarray(demo["actions"])) > 1.0)),
        "replay_observations": replay_obs, "replay_env_rewards": env_rewards, "replay_success": replay_success,
        "states": {k: np.stack(v) for k, v in states.items()},
    }


def human_episodes(demos: list[dict], reward: str = "d4rl"):
    """Yield (episode dict, replay report) per demo, in the rollout chunk layout (one episode, unbatched).

    observations: the T recorded ones plus the observation the replay of the last action produced (Minari needs
    T+1). rewards: the recorded rewards (hand_dapg v0 env, which already uses D4RL's sign) for 'd4rl'; for 'env'
    the gymnasium-robotics v1 reward of the same transitions (recorded + 0.2 * hand-handle distance).
    success: per step, hinge >= 1.35 rad in the observation after the step (recorded; the replayed last one).
    state: env state rows of the replay (T+1).
    """
    spec = adroit_spec("door")
    env = make_env("door", max_episode_steps=max(len(d["actions"]) for d in demos) + 1)
    offset = _handle_offset(env)
    try:
        for demo in demos:
            rep = replay_demo(env, demo, offset)
            rec_obs = np.asarray(demo["observations"], dtype=np.float64)
            obs = np.concatenate([rec_obs, rep["replay_observations"][-1:]], axis=0)
            d4rl_rewards = np.asarray(demo["rewards"], dtype=np.float64)
            rewards = d4rl_rewards if reward == "d4rl" else d4rl_rewards + 0.2 * spec.hand_object_distance(obs[1:])
            success = obs[1:, 28] >= DOOR_SUCCESS_HINGE
            T = len(rec_obs)
            err = np.abs(rep["replay_observations"][:T, :38] - rec_obs[:, :38])  # [38] is a +-1 flag
            report = {
                "steps": T, "start_error": rep["start_error"], "artz": float(rep["start_state"]["qpos"][0]),
                "replay_obs_abs_err_median": float(np.median(err)), "replay_obs_abs_err_max": float(err.max()),
                "replay_hinge_abs_err_max": float(np.max(err[:, 28])),
                "recorded_success": spec.d4rl_episode_success(success),
                "replay_success": spec.d4rl_episode_success(rep["replay_success"]),
                "n_clipped_action_entries": rep["n_clipped_action_entries"],
            }
            episode = {"observations": obs, "actions": rep["actions"], "rewards": rewards, "success": success,
                       **{f"state/{k}": v for k, v in rep["states"].items()}}
            yield episode, report
    finally:
        env.close()
