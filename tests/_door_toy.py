"""A synthetic one-goal door for the guidance-law tests (no simulator): the data only ever opens to 90 degrees.

State (S = 4), like the Adroit door, encodes the door angle more than once: hinge angle theta [0], the handle
position on the door leaf (R cos theta, R sin theta) [1:3] and an open flag (+1 above 1.0 rad, else -1) [3].
Action (A = 1): the hinge velocity command u in [-1, 1]; theta' = clip(theta + 0.1 u, 0, THETA_MAX).
Every demonstration starts near closed and opens to 90 degrees, then holds: a planner that imitates the data ends
at 90 whatever it is asked; only guidance can make it stop at another angle.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from methods.base import EpisodeBatch, PlanningProblem

S, A, G = 4, 1, 1
R = 0.5  # handle distance from the hinge axis
THETA_MAX = 2.2
FLAG_AT = 1.0  # rad, as the Adroit door's open flag
FIELDS = {"hinge": (0, 1), "handle": (1, 3), "open_flag": (3, 4)}
ROLES = {"object": ("hinge",), "goal_quantity": ("hinge",)}


def encodings(theta):
    """Every state entry that encodes the door angle, as a differentiable function of it: (..., 3) -> handle, flag."""
    flag = torch.where(theta > FLAG_AT, 1.0, -1.0).to(theta) if torch.is_tensor(theta) else \
        np.where(theta > FLAG_AT, 1.0, -1.0)
    lib = torch if torch.is_tensor(theta) else np
    return lib.stack([R * lib.cos(theta), R * lib.sin(theta), flag], -1)


def goal_energy(states, goal):
    return -(states[..., 0] - goal[:, None, 0]).abs().mean(dim=1)


def derive_encodings(states, ref):
    """The handle position and the flag re-derived from the hinge angle (the toy's door frame never moves)."""
    return torch.cat([states[..., :1], encodings(states[..., 0])], -1)


def problem(**kw) -> PlanningProblem:
    return PlanningProblem(
        task_id="toy_door", obs_dim=S, action_dim=A, goal_dim=G, cond_dim=1, fields=FIELDS, roles=ROLES,
        goal_energy=goal_energy, goal_condition=lambda s, g: g[:, :1] - s[:, :1],
        goal_inpaint=lambda g: ([0], g[:, :1]), in_hand=False, contact_threshold=0.1, guidance_scale=1000.0,
        max_episode_steps=48, extras={"derive_encodings": derive_encodings, "object_free_change": (0.1,), **kw})


def state(theta: np.ndarray) -> np.ndarray:
    theta = np.asarray(theta, np.float64)
    return np.concatenate([theta[..., None], encodings(theta)], -1)


def step(s: np.ndarray, u: np.ndarray) -> np.ndarray:
    theta = np.clip(s[..., 0] + 0.1 * np.clip(np.asarray(u)[..., 0], -1, 1), 0.0, THETA_MAX)
    return state(theta)


def episodes(n: int = 64, T: int = 48, seed: int = 0, noise: float = 0.3) -> EpisodeBatch:
    """Expert demonstrations with Gaussian action noise (like DAPG's stochastic policies, std 0.05-0.6)."""
    rng = np.random.default_rng(seed)
    obs, acts, goals = [], [], []
    for _ in range(n):
        s = state(rng.uniform(0.0, 0.2))
        ss, aa = [s], []
        for _ in range(T):
            u = np.array([np.clip((math.pi / 2 - s[0]) / 0.1, -1, 1) * 0.8 + rng.normal(0, noise)])
            s = step(s, u)
            ss.append(s)
            aa.append(np.clip(u, -1, 1))
        obs.append(np.asarray(ss, np.float32))
        acts.append(np.asarray(aa, np.float32))
        goals.append(np.array([math.pi / 2], np.float32))
    return EpisodeBatch(obs, acts, goals, dataset_id="toy-door-v0", dataset_hash="toy-door")


def rollout(planner, goal_rad: float, n: int = 8, T: int = 48, execute: int = 4, seed: int = 0) -> np.ndarray:
    """Receding-horizon episodes in the toy's own dynamics; returns the final hinge angles (rad)."""
    rng = np.random.default_rng(1000 + seed)
    s = state(rng.uniform(0.0, 0.2, n))
    gen = torch.Generator().manual_seed(seed)
    goal = torch.full((n, 1), goal_rad)
    planner.reset()
    for _ in range(T // execute):
        plan = planner.plan(torch.as_tensor(s, dtype=torch.float32), goal, generator=gen)
        for k in range(execute):
            s = step(s, plan.actions[:, k].numpy().astype(np.float64))
    return s[:, 0]
