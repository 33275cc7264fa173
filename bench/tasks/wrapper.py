"""`TaskEnv`: a gymnasium wrapper that turns an env into one task (goal sampling, goal application, scoring)."""
from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers the Adroit and Shadow Hand ids)
import numpy as np

from bench.tasks.rules import stack_observations

# Goal draws use their own stream: gymnasium seeds the env's np_random with SeedSequence(seed), the same stream as
# np.random.default_rng(seed), so drawing goals from default_rng(seed) would repeat the env's own reset draws
# (relocate: the target would equal the ball position draws). The salt decorrelates the two.
GOAL_SEED_SALT = 0x60A1


def goal_rng(seed: int) -> np.random.Generator:
    """The generator test goals are drawn from for the episode seed `seed`."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), GOAL_SEED_SALT]))


gym.register_envs(gymnasium_robotics)


def make_base_env(task: "bench.tasks.base.TaskSpec", **kwargs) -> gym.Env:
    """`gym.make` of the task's env with its episode length and model edits (no goal handling)."""
    kw = dict(task.env_kwargs)
    kw.update(kwargs)
    kw.setdefault("max_episode_steps", task.max_episode_steps)
    env = gym.make(task.env_id, **kw)
    for edit in task.model_edits:
        edit.apply(env)
    return env


class TaskEnv(gym.Wrapper):
    """Builds the task's env; `reset(seed=s)` draws the goal from s, applies it and reports it in `info['goal']`.

    Each `step` adds `info['goal_met']` (the rule's per-step flag) and, when the episode ends (truncation at
    `max_episode_steps`, or termination), `info['task_success']`. `episode_success()` is the verdict so far.

    Goals: with `seed_goal=True` (default) every seeded reset draws its goal from `goal_rng(seed)`, so the same seed
    gives the same goal and the same observation; an unseeded reset continues the last generator. With
    `seed_goal=False` the goal generator is seeded once (from the first seeded reset) and then only continues.
    `reset(options={"goal": g})` uses goal `g` instead of drawing one (e.g. to sweep door angles). Drawn goals come
    from the `goal_side` of a half-side split: "test" (the reported side) or "train" (the training data's side).
    """

    def __init__(self, task: "bench.tasks.base.TaskSpec", seed_goal: bool = True, rule: str | None = None,
                 goal_side: str = "test", **kwargs: Any):
        task.check_goal_side(goal_side)  # before the simulator is built, so a bad side leaves nothing open
        super().__init__(make_base_env(task, **kwargs))
        self.task = task
        self.rule = task.get_rule(rule)
        self.seed_goal = seed_goal
        self.goal_side = goal_side
        self._goal_rng: np.random.Generator | None = None
        self.goal: dict | None = None
        self._obs: list = []
        self._infos: list[dict] = []

    # -- gymnasium API --
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        goal = options.pop("goal", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if seed is not None and (self.seed_goal or self._goal_rng is None):
            self._goal_rng = goal_rng(seed)
        if self._goal_rng is None:
            self._goal_rng = np.random.default_rng()
        if goal is None:
            goal = self.task.sample_goal(self._goal_rng, self.goal_side)
        self.goal = copy.deepcopy(goal)
        obs = self.task.goal_space.apply(self.env, self.goal, obs, info)
        info = dict(info)
        info["goal"] = copy.deepcopy(self.goal)
        self._obs, self._infos = [], []
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        self._obs.append(copy.deepcopy(obs))
        self._infos.append({k: v for k, v in info.items() if np.isscalar(v) or isinstance(v, (bool, np.bool_))})
        info["goal_met"] = bool(self.rule.step_met(obs, self.goal, info))
        if terminated or truncated:
            info["task_success"] = self.episode_success()
        return obs, reward, terminated, truncated, info

    # -- scoring --
    def trajectory(self):
        """(post-step observations, per-step infos) of the episode so far, as arrays."""
        obs = stack_observations(self._obs)
        keys = set().union(*[i.keys() for i in self._infos]) if self._infos else set()
        infos = {k: np.asarray([i.get(k) for i in self._infos]) for k in keys
                 if all(k in i for i in self._infos)}
        return obs, infos

    def episode_success(self) -> bool:
        if not self._obs:
            return False
        obs, infos = self.trajectory()
        return self.rule.evaluate(obs, self.goal, infos)

    @property
    def goal_vector(self) -> np.ndarray:
        return self.task.goal_vector(self.goal)
