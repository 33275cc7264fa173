"""The types of a family's ghost-state map (`EnvFamily.ghost`), and the MuJoCo lookups its fits read.

A `GhostMap` says how a (predicted) observation becomes a MuJoCo qpos for the film (`bench.report.ghost`, whose
docstring gives each family's map in words): observation entries COPIED into qpos, qpos entries FITTED to observed
positions through kinematics, and observation entries only DERIVED from the pose.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Fit:
    """qpos entries solved so that `residual(model, data, obs)` (feature of the pose - observed value) is 0."""

    qpos: tuple[int, ...]
    obs: tuple[int, ...]
    residual: Callable


@dataclass(frozen=True)
class GhostMap:
    copies: tuple[tuple[int, int, int], ...]  # (obs start, qpos start, n): qpos[q:q+n] = obs[o:o+n]
    fits: tuple[Fit, ...] = ()
    derived: tuple[int, ...] = ()  # obs entries implied by the set pose (not used; reproduced for a real state)

    @property
    def set_obs(self) -> tuple[int, ...]:
        """Observation entries the ghost's pose reproduces (copied, fitted or derived)."""
        idx = [o + i for o, _, n in self.copies for i in range(n)]
        idx += [i for f in self.fits for i in f.obs]
        return tuple(sorted(set(idx) | set(self.derived)))

    @property
    def set_qpos(self) -> tuple[int, ...]:
        idx = [q + i for _, q, n in self.copies for i in range(n)] + [i for f in self.fits for i in f.qpos]
        return tuple(sorted(idx))


def mujoco_module():
    import mujoco

    return mujoco


def site_position(model, data, name: str) -> np.ndarray:
    mj = mujoco_module()
    return data.site_xpos[mj.mj_name2id(model, mj.mjtObj.mjOBJ_SITE, name)]


def body_id(model, name: str) -> int:
    mj = mujoco_module()
    return mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, name)


__all__ = ["Fit", "GhostMap", "body_id", "mujoco_module", "site_position"]
