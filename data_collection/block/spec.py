"""The Shadow Hand block env as the collector sees it: its id, episode length, dataset id and success rule.

`bench.tasks.block` builds its tasks on these, so the benchmark and the collector agree on them while
`data_collection` imports nothing of `bench` (bench depends on data_collection, not the reverse).
"""
from __future__ import annotations

import numpy as np
from gymnasium_robotics.utils import rotations

ENV_ID = "HandManipulateBlockRotateZ-v1"
MAX_STEPS = 100
DATASET_ID = "dexbench/block-rotate-z/tqc-expert-v0"
ROT_TOL = 0.1  # rad: the env's is_success threshold on the rotation error (position ignored)
# What `bench.tasks.block.BLOCK_FULL.rule.describe()` says; part of a collected set's recipe (its provenance)
SUCCESS_RULE = f"BlockRotated(rot_tol={ROT_TOL:g}) at the final step"


def rotation_error(q_achieved, q_goal) -> np.ndarray:
    """The env's rotation distance (manipulate.py `_goal_distance`), batched over leading axes."""
    q_achieved = np.asarray(q_achieved, dtype=np.float64)
    q_goal = np.broadcast_to(np.asarray(q_goal, dtype=np.float64), q_achieved.shape)
    diff = rotations.quat_mul(q_achieved, rotations.quat_conjugate(q_goal))
    return 2.0 * np.arccos(np.clip(diff[..., 0], -1.0, 1.0))


def rotated_at_final_step(achieved_goal, goal_quat) -> bool:
    """The task's rule on post-step `achieved_goal` rows (T, 7): rotation error < ROT_TOL at the last row."""
    rows = np.atleast_2d(np.asarray(achieved_goal))
    return bool(len(rows) > 0 and rotation_error(rows[-1, 3:7], goal_quat) < ROT_TOL)
