"""The ghost of a planned state: observation -> MuJoCo qpos, for `bench.report.render`.

`ghost_qpos(task, obs, template_qpos, model)` (per family: `EnvFamily.ghost` in `bench/tasks/<env>.py`): entries the
observation gives are COPIED; entries that follow from observed positions only through kinematics are FITTED
(Levenberg-Marquardt on `mj_kinematics`, from the template's values); everything else is KEPT from the template,
i.e. the real simulator's qpos at that step. The model is shared with the real env, so per-episode model state
(door frame position, nail board, ball start, pen / relocate targets) is the real one.

* door (qpos 30): COPIED qpos[1:28] <- obs[0:27] (arm rotations, wrist, fingers), hinge qpos[28] <- obs[28],
  latch qpos[29] <- obs[27]. FITTED the arm slide ARTz qpos[0] (not observed) <- palm position obs[29:32].
  KEPT nothing.
* pen (qpos 30): COPIED qpos[0:24] <- obs[0:24] (wrist, fingers). FITTED the pen's 3 slides + 3 hinges qpos[24:30]
  <- pen position obs[24:27] and pen axis obs[33:36]. KEPT the pen's roll about its own axis (not observed:
  the fit leaves that direction at the real value); the target orientation (model state).
* hammer (qpos 33): COPIED qpos[0:27] <- obs[0:27] (arm rotations, wrist, fingers, nail slide). FITTED the
  hammer's 6 joints qpos[27:33] <- hammer position obs[36:39] and Euler angles obs[39:42]. KEPT nothing.
* relocate (qpos 36): COPIED qpos[0:30] <- obs[0:30] (arm slides and rotations, wrist, fingers). FITTED the ball
  slides qpos[30:33] <- palm - ball obs[30:33] and ball - target obs[36:39] (least squares of both). KEPT the
  ball's rotation qpos[33:36] (not observed); the target position (model state).
* block (qpos 38): COPIED qpos[0:24] <- obs[0:24] (hand), block pose qpos[24:31] <- obs[54:61] (quaternion
  normalised). FITTED nothing. KEPT nothing; the goal marker (target joint qpos[31:38]) is placed from the goal
  as `env.render` does.

Derived (implied by the pose, not used): door handle, palm - handle, open flag obs[32:39]; pen target axis and
pen - target entries obs[36:45]; hammer palm obs[33:36] and nail head obs[42:45]; relocate palm - target
obs[33:36]. Never shown: velocities (pen obs[27:33], hammer obs[27:33], block obs[24:54]) and the hammer's nail
touch sensor obs[45]. Predicted joint values are not clipped to joint ranges: an impossible pose is shown as it
is. Adroit observations read positions before the last physics substep (after `mj_step`, MuJoCo's positions lag
qpos by one substep of 2 ms), so even a perfect prediction's fitted entries are off by that motion (<~1e-2; the
round-trip is exact for an observation computed from the current qpos).
"""
from __future__ import annotations

import numpy as np

from bench.tasks.ghost_layout import Fit, GhostMap, mujoco_module as _mj  # noqa: F401 (Fit, GhostMap: this API)

BLOCK_TARGET_OFFSET_X = 0.15  # manipulate.py `_render_callback`: the goal marker sits 0.15 beside the block


def ghost_map(task) -> GhostMap:
    gm = task.family.ghost
    if gm is None:
        raise ValueError(f"task {task.id}: env family {task.family.name!r} declares no ghost map")
    return gm


def _residual(model, data, fit: Fit, obs) -> np.ndarray:
    _mj().mj_kinematics(model, data)
    return np.array(fit.residual(model, data, obs), dtype=np.float64)


def _solve(model, data, fit: Fit, obs, iters: int = 100, tol: float = 1e-10, eps: float = 1e-7) -> None:
    """Levenberg-Marquardt on data.qpos[fit.qpos] (in place; finite-difference Jacobian of `mj_kinematics`),
    from the template's values: directions the residual does not see (the pen's roll) keep them."""
    idx = np.asarray(fit.qpos)
    r = _residual(model, data, fit, obs)
    lam = 1e-6
    for _ in range(iters):
        cost = float(r @ r)
        if np.max(np.abs(r)) < tol:
            break
        q0 = data.qpos[idx].copy()
        jac = np.empty((r.size, idx.size))
        for j, i in enumerate(idx):
            data.qpos[i] = q0[j] + eps
            jac[:, j] = (_residual(model, data, fit, obs) - r) / eps
            data.qpos[i] = q0[j]
        jtj, g = jac.T @ jac, jac.T @ r
        while lam < 1e10:
            data.qpos[idx] = q0 + np.linalg.solve(jtj + lam * (np.diag(np.diag(jtj)) + np.eye(idx.size)), -g)
            r_new = _residual(model, data, fit, obs)
            if float(r_new @ r_new) < cost:
                r, lam = r_new, max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        else:  # no step lowers the residual: a (local) minimum
            data.qpos[idx] = q0
            break
    _mj().mj_kinematics(model, data)


def ghost_qpos(task, obs, template_qpos, model, data=None) -> np.ndarray:
    """The qpos that shows the (predicted) observation `obs` of `task` in `model` (see the module docstring).

    `obs` is the flat state vector (block: the `observation` entry); `template_qpos` gives every entry the
    observation does not determine (the real sim's qpos at that step). `data` is a scratch `MjData` of `model`
    (made if None; its state is overwritten). Non-finite predicted entries leave the template's values."""
    mujoco = _mj()
    gm = ghost_map(task)
    obs = np.asarray(obs, dtype=np.float64)
    finite = np.isfinite(obs)
    data = mujoco.MjData(model) if data is None else data
    data.qpos[:] = np.asarray(template_qpos, dtype=np.float64)
    for o, q, n in gm.copies:
        data.qpos[q:q + n] = np.where(finite[o:o + n], obs[o:o + n], data.qpos[q:q + n])
    mujoco.mj_normalizeQuat(model, data.qpos)  # free / ball joints (the block's quaternion)
    for fit in gm.fits:
        if finite[list(fit.obs)].all():
            _solve(model, data, fit, obs)
    return data.qpos.copy()
