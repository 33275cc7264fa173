"""Composition of energy terms: a product of experts, i.e. a *sum* of rewards, with DexHandDiff's dual phase.

``reward = sum_k w_k c_k r_k`` over the terms ``r_k`` of a ``GuideSpec``, where each term is gated by its phase:

* ``"always"`` terms count in both phases (dynamics; alignment by default, see below);
* ``"contact"`` terms (goal, object change, fingers) are multiplied by the phase mask ``m``;
* ``"pre"`` terms are multiplied by ``1 - m`` (set ``AlignTerm(phase="pre")`` for the paper's case equation, where
  alignment is dropped after contact; our default keeps it, as the hand should stay at the handle while the object
  moves -- the same split as "phase 1 guides the hand, phase 2 *adds* the object terms").

Phase mask (smooth): ``m = sigmoid((threshold - d) / width)`` with ``d`` the hand-to-contact distance of the
*current* state (``states[:, 0]``, the inpainted real observation, so ``m`` is a constant of the sampling run),
``threshold = problem.contact_threshold`` (0.1 m) and ``width`` (default 0.02 m): ~0 far from contact, 0.5 at the
threshold, ~1 at contact. ``problem.in_hand`` tasks (pen, block) and tasks with no contact point get ``m = 1``.

Adaptive scale (``adaptive=True``, the paper's ``self.scaling_factors``): on a term's first evaluation in an episode
``c_k = target_k / |r_k|`` is fixed *per batch item* (each row of a batched evaluation is its own episode; the
paper's listings use item 0 of the batch), so every term starts at its set magnitude (defaults from the paper's door
prompt: align 12, goal 30, object change 12, fingers 12, dynamics 1.2); the factors are kept until ``reset()`` (a new
episode; the planner also resets when the batch size changes). Factors are clamped to ``[0, max_factor]`` and a
term whose first magnitude is below ``min_magnitude`` keeps ``c = 1`` until it becomes measurable (a hinge penalty
that starts at exactly 0 would otherwise get an unbounded factor). With ``adaptive=False``, ``c_k = 1``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from methods.base import PlanningProblem
from methods.guidance.terms import (
    AlignTerm,
    DynamicsTerm,
    EnergyTerm,
    FingerTerm,
    GoalTerm,
    ObjectChangeTerm,
    TrajectoryView,
    contact_distance,
)

__all__ = ["ComposedGuide", "GuideSpec", "goal_spec", "interaction_spec", "phase_mask"]

PHASES = ("always", "pre", "contact")


def phase_mask(problem: PlanningProblem, current: torch.Tensor, width: float = 0.02) -> torch.Tensor:
    """Smooth contact mask ``(B,)`` of current states ``(B, S)``: 1 = object phase (see module docstring)."""
    b = current.shape[0]
    if problem.in_hand:
        return current.new_ones(b)
    d = contact_distance(problem, current)
    if d is None:
        return current.new_ones(b)
    return torch.sigmoid((problem.contact_threshold - d) / float(width))


@dataclass
class GuideSpec:
    terms: tuple[EnergyTerm, ...]
    phased: bool = True  # dual-phase gating; False: every term counts always
    phase_width: float = 0.02  # metres
    adaptive: bool = True
    max_factor: float = 1e4
    min_magnitude: float = 1e-6
    # when the adaptive factors are measured: "first" (the paper's listings: the term's first evaluation in the
    # episode, i.e. on the first denoising step's near-noise plan) or "clean" (on the last denoising step of a
    # plan, and for a phase-gated term only once its phase is on, e.g. at contact; unmeasured factors are 1)
    measure: str = "first"

    def __post_init__(self):
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate guidance terms {names}")
        if self.measure not in ("first", "clean"):
            raise ValueError(f"measure must be 'first' or 'clean', got {self.measure!r}")
        for t in self.terms:
            if t.phase not in PHASES:
                raise ValueError(f"term {t.name}: phase must be one of {PHASES}, got {t.phase!r}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.terms)


def interaction_spec(problem: PlanningProblem, *, dynamics: bool = True, soft_goal: bool = False,
                     align_phase: str = "always", object_delta: float | None = 0.0, finger_delta: float = 0.01,
                     adaptive: bool = True, phase_width: float = 0.02,
                     weights: dict[str, float] | None = None, measure: str = "first") -> GuideSpec:
    """DexHandDiff's composed guidance for ``problem``.

    Manipulation after contact (door, hammer, relocate): align (+ dynamics) before contact, goal + object change
    added after. In-hand (pen, block): ``eps = eps_goal + eps_finger + eps_dyn + eps_penalty`` (single phase)."""
    w = dict(weights or {})
    terms: list[EnergyTerm] = []
    if not problem.in_hand:
        terms.append(AlignTerm(weight=w.pop("align", 1.0), phase=align_phase))
    terms.append(GoalTerm(weight=w.pop("goal", 1.0), soft=soft_goal))
    terms.append(ObjectChangeTerm(weight=w.pop("object_change", 1.0), delta=object_delta))
    if problem.in_hand:
        terms.append(FingerTerm(weight=w.pop("fingers", 1.0), delta=finger_delta))
    if dynamics:
        terms.append(DynamicsTerm(weight=w.pop("dynamics", 1.0)))
    if w:
        raise ValueError(f"weights for terms not in this guide: {sorted(w)}")
    return GuideSpec(tuple(t for t in terms if t.applicable(problem)), phased=True, phase_width=phase_width,
                     adaptive=adaptive, measure=measure)


def goal_spec(*, dynamics: bool = False, object_only: bool = False, adaptive: bool = True,
              weights: dict[str, float] | None = None, measure: str = "first") -> GuideSpec:
    """Naive goal guidance (the ablation rows): the task's goal energy (+ dynamics), no phases, no contact terms."""
    w = dict(weights or {})
    terms: list[EnergyTerm] = [GoalTerm(weight=w.pop("goal", 1.0), phase="always", object_only=object_only)]
    if dynamics:
        terms.append(DynamicsTerm(weight=w.pop("dynamics", 1.0)))
    if w:
        raise ValueError(f"weights for terms not in this guide: {sorted(w)}")
    return GuideSpec(tuple(terms), phased=False, adaptive=adaptive, measure=measure)


class ComposedGuide:
    """A ``GuideSpec`` bound to a problem: ``guide(view) -> (B,)`` reward, with the episode's scaling factors."""

    def __init__(self, spec: GuideSpec, problem: PlanningProblem):
        self.spec = spec
        self.problem = problem
        self.scaling_factors: dict[str, torch.Tensor] = {}
        self.last_terms: dict[str, torch.Tensor] = {}
        self.last_mask: torch.Tensor | None = None
        self._fixed: set[str] = set()  # terms whose factors are all set (skips the bookkeeping)
        self.measuring = True  # spec.measure == "clean": the caller says whether this evaluation is of a clean plan

    def reset(self) -> None:
        """Start a new episode: forget the adaptive scaling factors."""
        self.scaling_factors = {}
        self._fixed = set()

    def mask(self, view: TrajectoryView) -> torch.Tensor:
        if not self.spec.phased:
            return view.zeros() + 1.0
        return phase_mask(self.problem, view.states[:, 0].detach(), self.spec.phase_width)

    def _factor(self, name: str, r: torch.Tensor, gate=1.0) -> torch.Tensor | float:
        if not self.spec.adaptive:
            return 1.0
        have = self.scaling_factors.get(name)
        if have is not None and have.shape == r.shape and name in self._fixed:
            return have  # every item's factor is set: nothing left to measure this episode
        target = next(t.target for t in self.spec.terms if t.name == name)
        mag = r.detach().abs()
        if have is not None and have.shape != r.shape:
            have = None
        if have is None:
            have = torch.full_like(mag, float("nan"))
        todo = torch.isnan(have) & (mag > self.spec.min_magnitude)
        if self.spec.measure == "clean":  # only on a finished plan, and a gated term only where its phase is on
            todo = todo & self.measuring & (torch.as_tensor(gate, dtype=mag.dtype, device=mag.device) > 0.5)
        new = (target / mag.clamp_min(self.spec.min_magnitude)).clamp(0.0, self.spec.max_factor)
        have = torch.where(todo, new, have)
        self.scaling_factors[name] = have
        unset = torch.isnan(have)
        if not bool(unset.any()):
            self._fixed.add(name)
            return have
        return torch.where(unset, torch.ones_like(have), have)

    def fixed_factors(self, batch: int) -> dict[str, torch.Tensor] | None:
        """This episode's scaling factors once every term's is set for a batch of ``batch`` items (``{}`` without
        adaptive scaling): with them ``evaluate`` is a pure function of the view. None while some are unmeasured."""
        if not self.spec.adaptive:
            return {}
        out = {}
        for term in self.spec.terms:
            f = self.scaling_factors.get(term.name)
            if f is None or term.name not in self._fixed or tuple(f.shape) != (batch,):
                return None
            out[term.name] = f
        return out

    def evaluate(self, view: TrajectoryView, factors: dict[str, torch.Tensor] | None = None):
        """``(reward (B,), {term: reward}, phase mask)``. ``factors``: the scaling factors to use; None measures
        this episode's on first use (``_factor``), which updates the guide's state."""
        m = self.mask(view)
        total = view.zeros()
        terms = {}
        for term in self.spec.terms:
            r = term.reward(view)
            gate = 1.0 if not self.spec.phased or term.phase == "always" else (m if term.phase == "contact" else 1 - m)
            c = self._factor(term.name, r, gate) if factors is None else factors.get(term.name, 1.0)
            total = total + gate * term.weight * c * r
            terms[term.name] = r
        return total, terms, m

    def __call__(self, view: TrajectoryView) -> torch.Tensor:
        total, terms, m = self.evaluate(view)
        self.last_terms = {k: v.detach() for k, v in terms.items()}
        self.last_mask = m.detach()
        return total
