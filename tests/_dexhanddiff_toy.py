"""A synthetic 2-D push task for the DexHandDiff tests (no simulator).

State (S = 5): palm (x, y) [0:2], contact point (x, y) [2:4] (a handle on the object, at (obj, 0.5)), object
coordinate [4]. Action (A = 2): palm velocity; palm' = palm + 0.1 a; once the palm is within 0.1 of the contact,
the object follows the palm's x motion. Goal: the object coordinate (G = 1)."""
from __future__ import annotations

import numpy as np


from methods.base import EpisodeBatch, PlanningProblem

S, A, G = 5, 2, 1
FIELDS = {"palm": (0, 2), "contact": (2, 4), "obj": (4, 5)}
ROLES = {"hand": ("palm",), "palm": ("palm",), "contact": ("contact",), "object": ("obj",),
         "goal_quantity": ("obj",), "fingers": ("palm",)}


def goal_energy(states, goal):
    return -(states[..., 4] - goal[:, None, 0]).abs().mean(dim=1)


def goal_condition(state, goal):
    return goal[:, :1] - state[:, 4:5]


def goal_inpaint(goal):
    return [4], goal[:, :1]


def problem(in_hand: bool = False, **kw) -> PlanningProblem:
    return PlanningProblem(
        task_id="toy_push", obs_dim=S, action_dim=A, goal_dim=G, cond_dim=1, fields=FIELDS, roles=ROLES,
        goal_energy=goal_energy, goal_condition=goal_condition, goal_inpaint=goal_inpaint, in_hand=in_hand,
        contact_threshold=0.1, guidance_scale=1000.0, max_episode_steps=40, **kw,
    )


def step(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    s = s.copy()
    near = np.linalg.norm(s[0:2] - s[2:4]) < 0.1
    s[0:2] = s[0:2] + 0.1 * a
    if near:
        s[4] = s[4] + 0.1 * a[0]
        s[2] = s[4]
    return s


def episodes(n: int = 16, T: int = 30, seed: int = 0) -> EpisodeBatch:
    rng = np.random.default_rng(seed)
    obs, acts, goals = [], [], []
    for _ in range(n):
        o = rng.uniform(-0.3, 0.0)
        s = np.array([rng.uniform(-1, 1), rng.uniform(-1, 0), o, 0.5, o], np.float64)
        g = rng.uniform(0.3, 0.8)
        ss, aa = [s], []
        for _ in range(T):
            if np.linalg.norm(s[0:2] - s[2:4]) >= 0.08:
                a = np.clip((s[2:4] - s[0:2]) / 0.1, -1, 1) * 0.8
            else:
                a = np.array([np.clip((g - s[4]) / 0.1, -1, 1) * 0.8, 0.0])
            a = a + rng.normal(0, 0.02, 2)
            s = step(s, a)
            ss.append(s)
            aa.append(a)
        obs.append(np.asarray(ss, np.float32))
        acts.append(np.asarray(aa, np.float32))
        goals.append(np.array([g], np.float32))
    return EpisodeBatch(obs, acts, goals, dataset_id="toy-push-v0", dataset_hash="toy")
