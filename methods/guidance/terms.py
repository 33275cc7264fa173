"""Energy terms of DexHandDiff's guidance, on the *unnormalised* planned trajectory.

Every term maps a ``TrajectoryView`` (planned states ``(B, H, S)`` and actions ``(B, H, A)`` in physical units, their
normalised twins, the goal, the problem) to a reward ``(B,)`` to maximise (reward = -energy). Each term is a mean over
the horizon (the paper: "each guidance component is normalized over the trajectory horizon"), so its size does not
grow with ``H``. Terms read the state only through the problem's named fields and roles (``methods.base``):

* ``AlignTerm``       -- pre-grasp alignment: ``-mean_t |palm_t - contact_t|`` (the paper's eps_align).
* ``GoalTerm``        -- the task-achieving term eps_succ: ``problem.goal_energy``; or, with ``soft=True``, the
  paper's "soft goals": the goal dims of ``problem.goal_inpaint(goal)`` pulled toward a target interpolated linearly
  from their current value (t = 0) to the goal (t = H-1): ``-mean_t |s_t[g] - ((1-a_t) s_0[g] + a_t g*)|``,
  ``a_t = t / (H-1)``; with ``object_only=True`` the gradient reaches only the object-role dims (the LLM table's
  "naive guide": goal on the object state alone).
* ``DynamicsTerm``    -- eps_dyn = ``|s_{t+1} - T(s_t, a_t)|^2`` with the learned dynamics model, in *normalised*
  space (where ``T`` was trained), mean over the ``H - 1`` transitions; for state-only plans ``a_t`` comes from the
  inverse dynamics model ``a_t = f(s_t, s_{t+1})``.
* ``ObjectChangeTerm`` -- eps_penalty: ``h = 1 - H(|s^{t+1}_obj - s^t_obj| - delta)``; we use its smooth hinge
  ``-mean_t sum_d relu(|ds_d| - delta)`` (delta = 0: an L1 penalty on every object-state change).
* ``FingerTerm``      -- in-hand tasks: the paper's ``h_finger = H(|ds_fingers| - delta_3)`` (fingers must move
  when the object moves: no "ghost" rotation of the object), as ``mean_t log sigmoid((rms_t - delta_3)/width)`` with
  ``rms_t`` the RMS finger-joint change of step t (the log of a smoothed Heaviside, ~0 once the fingers move more
  than delta_3, a linear push when they are still), plus a *hold* part keeping the object with the hand:
  ``-mean_t |palm_t - contact_t|`` where the palm is observed, else ``-mean_t |contact_t - contact_0|`` (pen,
  block: the hand base is fixed, so the object staying where it is held means it is not dropped).

Where a term's inputs do not exist for a task (no palm/contact, no object role) it contributes 0 and says so in
``applicable(problem)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar

import torch
from torch.nn import functional as F

from methods.base import PlanningProblem

__all__ = [
    "AlignTerm",
    "DynamicsTerm",
    "EnergyTerm",
    "FingerTerm",
    "GoalTerm",
    "ObjectChangeTerm",
    "TrajectoryView",
    "contact_displacement",
    "contact_distance",
    "resolve_dims",
    "take",
]

_EPS = 1e-8


# ---------------------------------------------------------------------------------------------------------------
# Layout helpers
# ---------------------------------------------------------------------------------------------------------------
def resolve_dims(problem: PlanningProblem, role: str, *fallbacks: str) -> list[int]:
    """State dims of ``role``; if the role is absent, of the field of that name; then of each fallback the same
    way (e.g. ``resolve_dims(p, "fingers", "hand")``)."""
    for name in (role, *fallbacks):
        if name in problem.roles:
            dims = problem.role_dims(name)
            if dims:
                return dims
        elif name in problem.fields:
            return problem.dims(name)
    return []


def take(x: torch.Tensor, dims: list[int]) -> torch.Tensor:
    """``x[..., dims]``, as a view when the dims are contiguous (cheaper forward and backward than a gather, same
    values and gradients)."""
    if dims and dims[-1] - dims[0] == len(dims) - 1 and all(b == a + 1 for a, b in zip(dims, dims[1:])):
        return x[..., dims[0]:dims[-1] + 1]
    return x[..., dims]


def contact_displacement(problem: PlanningProblem, states: torch.Tensor) -> torch.Tensor | None:
    """Palm-minus-contact vector ``(..., k)`` or None: the ``contact_offset`` role if present (relocate observes
    only relative vectors), else ``palm - contact`` when both roles name equally many dims."""
    off = resolve_dims(problem, "contact_offset")
    if off:
        return take(states, off)
    palm, contact = resolve_dims(problem, "palm"), resolve_dims(problem, "contact")
    if palm and contact and len(palm) == len(contact):
        return take(states, palm) - take(states, contact)
    return None


def _norm(x: torch.Tensor) -> torch.Tensor:
    """Smooth L2 norm over the last axis (finite gradient at 0)."""
    return torch.sqrt((x * x).sum(-1) + _EPS)


def contact_distance(problem: PlanningProblem, states: torch.Tensor) -> torch.Tensor | None:
    """Hand-to-contact distance ``(...)`` of states ``(..., S)`` in metres, or None when the task has no contact
    point. ``problem.extras["contact_distance"]`` (the task's own definition) takes precedence."""
    fn = problem.extras.get("contact_distance") if problem.extras else None
    if fn is not None:
        return fn(states)
    d = contact_displacement(problem, states)
    return None if d is None else _norm(d)


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class TrajectoryView:
    """What a term sees. ``states``/``actions`` are physical (differentiable functions of the sampled x0);
    ``states_n``/``actions_n`` the same in normalised space. ``actions`` of state-only plans come from the inverse
    dynamics model (``actions_inferred``)."""

    problem: PlanningProblem
    states: torch.Tensor  # (B, H, S)
    actions: torch.Tensor | None  # (B, H, A)
    states_n: torch.Tensor
    actions_n: torch.Tensor | None
    goal: torch.Tensor  # (B, G)
    dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None  # normalised (s, a) -> s'
    actions_inferred: bool = False

    @property
    def batch(self) -> int:
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        return self.states.shape[1]

    def zeros(self) -> torch.Tensor:
        return self.states.new_zeros(self.batch)


@dataclass
class EnergyTerm:
    """Base: ``weight`` multiplies the reward; ``target`` is the magnitude the adaptive scale gives the term on the
    first evaluation of an episode; ``phase`` is ``"always"`` or ``"contact"`` (gated by the dual-phase mask)."""

    weight: float = 1.0
    target: float = 1.0
    phase: str = "always"
    name: ClassVar[str] = "term"

    def applicable(self, problem: PlanningProblem) -> bool:
        return True

    def reward(self, view: TrajectoryView) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class AlignTerm(EnergyTerm):
    target: float = 12.0
    name: ClassVar[str] = "align"

    def applicable(self, problem):
        return contact_displacement(problem, torch.zeros(1, problem.obs_dim)) is not None or bool(
            problem.extras and problem.extras.get("contact_distance") is not None)

    def reward(self, view):
        d = contact_distance(view.problem, view.states)
        if d is None:
            return view.zeros()
        return -d.mean(dim=1)


@dataclass
class GoalTerm(EnergyTerm):
    target: float = 30.0
    phase: str = "contact"
    soft: bool = False  # the paper's soft goals (interpolated from the current state toward the goal)
    object_only: bool = False  # gradient only into the object-role dims ("naive guide")
    name: ClassVar[str] = "goal"

    def reward(self, view):
        states = view.states
        if self.object_only:
            obj = resolve_dims(view.problem, "object", "goal_quantity")
            keep = torch.zeros(states.shape[-1], dtype=torch.bool, device=states.device)
            keep[obj] = True
            states = torch.where(keep, states, states.detach())
        if not self.soft:
            r = view.problem.goal_energy(states, view.goal)
            if r.shape != (view.batch,):
                raise ValueError(f"problem.goal_energy returned {tuple(r.shape)}, expected ({view.batch},)")
            return r
        dims, values = view.problem.goal_inpaint(view.goal)
        dims = list(dims)
        h = view.horizon
        alpha = torch.linspace(0.0, 1.0, h, device=states.device, dtype=states.dtype).view(1, h, 1)
        start = take(states[:, :1], dims).detach()
        soft_target = (1 - alpha) * start + alpha * values.to(states)[:, None, :]
        return -_norm(take(states, dims) - soft_target).mean(dim=1)


@dataclass
class DynamicsTerm(EnergyTerm):
    target: float = 1.2
    name: ClassVar[str] = "dynamics"

    def reward(self, view):
        if view.dynamics is None or view.actions_n is None or view.horizon < 2:
            return view.zeros()
        s, a = view.states_n, view.actions_n
        pred = view.dynamics(s[:, :-1], a[:, :-1])
        return -((s[:, 1:] - pred) ** 2).sum(-1).mean(dim=1)


@dataclass
class ObjectChangeTerm(EnergyTerm):
    target: float = 12.0
    phase: str = "contact"
    # per-step change of each object dim allowed for free (physical units): a number for every dim, or None for
    # the task's own band (problem.extras["object_free_change"], one value per object dim; 0 where it has none)
    delta: float | None = 0.0
    name: ClassVar[str] = "object_change"

    def applicable(self, problem):
        return bool(resolve_dims(problem, "object"))

    def reward(self, view):
        obj = resolve_dims(view.problem, "object")
        if not obj or view.horizon < 2:
            return view.zeros()
        o = take(view.states, obj)
        ds = o[:, 1:] - o[:, :-1]
        mag = torch.sqrt(ds * ds + _EPS)
        delta = self.delta
        if delta is None:
            band = (view.problem.extras or {}).get("object_free_change")
            delta = torch.as_tensor(band, dtype=o.dtype, device=o.device) if band is not None else 0.0
        return -F.relu(mag - delta).sum(-1).mean(dim=1)


@dataclass
class FingerTerm(EnergyTerm):
    target: float = 12.0
    phase: str = "contact"
    delta: float = 0.01  # delta_3: finger joints (rad RMS per step) below this count as "not moving"
    width: float = 0.005  # softness of the smoothed Heaviside
    hold_weight: float = 1.0  # weight of the keep-the-object-in-hand part
    name: ClassVar[str] = "fingers"

    def applicable(self, problem):
        return bool(resolve_dims(problem, "fingers", "hand"))

    def reward(self, view):
        p = view.problem
        r = view.zeros()
        fingers = resolve_dims(p, "fingers", "hand")
        if fingers and view.horizon >= 2:
            f = take(view.states, fingers)
            df = f[:, 1:] - f[:, :-1]
            rms = torch.sqrt((df * df).mean(-1) + _EPS)
            r = r + F.logsigmoid((rms - self.delta) / self.width).mean(dim=1)
        if self.hold_weight:
            d = contact_distance(p, view.states) if contact_displacement(p, view.states) is not None else None
            if d is None:
                contact = resolve_dims(p, "contact")
                if contact:
                    c = take(view.states, contact)
                    d = _norm(c - c[:, :1].detach())
            if d is not None:
                r = r - self.hold_weight * d.mean(dim=1)
        return r
