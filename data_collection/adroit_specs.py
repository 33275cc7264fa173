"""Facts about the four Adroit envs (gymnasium-robotics 1.4.2) that data collection and tasks share.

Everything here was checked against the installed envs (see ../shared/reference/FACTS.md, section 2).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


def _door_hand_object_distance(obs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(obs[..., 35:38], axis=-1)


def _hammer_hand_object_distance(obs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(obs[..., 33:36] - obs[..., 36:39], axis=-1)


def _relocate_hand_object_distance(obs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(obs[..., 30:33], axis=-1)


@dataclass(frozen=True)
class AdroitSpec:
    task: str
    env_id: str
    obs_dim: int
    action_dim: int
    # D4RL and Minari cut pen episodes at 100 steps; the others use the registered 200.
    max_episode_steps: int
    # hand_dapg `evaluate_success`: an episode succeeds when *more than* this many steps report info['success'].
    d4rl_min_success_steps: int
    # D4RL reference scores (random, expert) for normalised returns.
    ref_min_score: float
    ref_max_score: float
    # Keys `set_env_state` / `initial_state_dict` accept (it asserts the exact key set).
    state_keys: tuple[str, ...]
    # gymnasium-robotics 1.4.2 rewards +0.1 * dist(hand, object) where D4RL rewards -0.1 * dist (upstream PR #220).
    # None where the reward has no such term (pen). Takes the observation returned by `step`.
    hand_object_distance: Callable[[np.ndarray], np.ndarray] | None

    def d4rl_reward(self, env_reward: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """The D4RL-comparable reward of a step, from the v1 reward and the observation after the step."""
        env_reward = np.asarray(env_reward, dtype=np.float64)
        if self.hand_object_distance is None:
            return env_reward
        return env_reward - 0.2 * self.hand_object_distance(np.asarray(next_obs))

    def d4rl_episode_success(self, step_success: np.ndarray) -> bool:
        """D4RL's episode success rule over the per-step success flags of one episode."""
        return int(np.sum(np.asarray(step_success, dtype=bool))) > self.d4rl_min_success_steps

    def normalised_score(self, d4rl_return: float) -> float:
        return 100.0 * (d4rl_return - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)


DOOR = AdroitSpec(
    "door", "AdroitHandDoor-v1", 39, 28, 200, 25, -56.512833, 2880.5693087298737,
    ("qpos", "qvel", "door_body_pos"), _door_hand_object_distance,
)
HAMMER = AdroitSpec(
    "hammer", "AdroitHandHammer-v1", 46, 26, 200, 25, -274.856578, 12794.134825156867,
    ("qpos", "qvel", "board_pos"), _hammer_hand_object_distance,
)
PEN = AdroitSpec(
    "pen", "AdroitHandPen-v1", 45, 24, 100, 20, 96.262799, 3076.8331017826877,
    ("qpos", "qvel", "desired_orien"), None,
)
RELOCATE = AdroitSpec(
    "relocate", "AdroitHandRelocate-v1", 39, 30, 200, 25, -6.425911, 4233.877797728884,
    ("qpos", "qvel", "obj_pos", "target_pos"), _relocate_hand_object_distance,
)
# The collectors' lookup by name (`--task door`); each spec carries its own name.
ADROIT_SPECS: dict[str, AdroitSpec] = {s.task: s for s in (DOOR, HAMMER, PEN, RELOCATE)}
ADROIT_TASKS = tuple(ADROIT_SPECS)  # ("door", "hammer", "pen", "relocate")


def adroit_spec(task: str) -> AdroitSpec:
    try:
        return ADROIT_SPECS[task]
    except KeyError:
        raise ValueError(f"unknown Adroit task {task!r}; valid: {', '.join(ADROIT_TASKS)}") from None


def env_state(env, spec: AdroitSpec) -> dict[str, np.ndarray]:
    """The env's state restricted to the keys `set_env_state` accepts (hammer and relocate return extras)."""
    state = env.unwrapped.get_env_state()
    return {k: np.asarray(state[k], dtype=np.float64).copy() for k in spec.state_keys}
