"""DexHandDiff (CVPR 2025): joint state-action diffusion with a learned dynamics model and interaction-aware
(dual-phase) composed guidance. One module; every registered variant is a configuration of it.

Model
-----
* The transition is ``[a_t, s_t]`` (``joint=True``: transition dim ``A + S``, actions first as in the paper's
  ``tau = [(a_0, s_0), ...]``; the paper-size U-Net at door is 3.97M parameters at dim 67) or ``s_t`` alone
  (``joint=False``: the state-only ablations, actions from Decision Diffuser's inverse dynamics
  ``a_t = f(s_t, s_{t+1})`` trained in the same loss). x0 prediction, K = 20, cosine schedule; the current state is
  inpainted at ``t = 0`` in training (no loss on it) and sampling.
* Dynamics model ``T(s, a) = s + f(s, a)`` (``methods.dynamics.DynamicsModel``: 3-layer MLP, BatchNorm, ReLU, 512),
  trained *jointly* in the planner's loss. The paper: "a learned dynamics model trained on demonstration data,
  constraining state-action generation via additional loss in diffusion training and serving as a guide in
  inference". We implement both readings of the training part:
    - ``dynamics_loss_weight``: MSE of ``T(s_t, a_t)`` against the data's ``s_{t+1}`` (real transitions of the
      training windows only: end padding is masked out);
    - ``consistency_loss_weight`` (joint model only): ``|s'_{t+1} - T(s'_t, a'_t)|^2`` on the *predicted* x0
      ``(a', s')`` of the denoiser, with ``T`` frozen for that term (detached weights, BatchNorm in eval mode) so the
      term shapes the denoiser and does not pull ``T`` away from the data. Default 0.1.
  At sampling ``T`` is the dynamics energy of the guide (``DynamicsTerm``; for ``joint=False`` through the inverse
  dynamics actions).

Guidance and the scale
----------------------
The composed guide (``methods.guidance``) is a reward on the *unnormalised* plan; the backbone takes its gradient
w.r.t. the normalised x0 (through the differentiable ``Normalizer.unnormalize``) and applies
``x0 += alpha * clip(g)`` (``Guidance(target="x0")``) with ``alpha = problem.guidance_scale`` (the paper's
{500, 1000, 2000}; ``guidance_scale`` overrides). A raw step of alpha ~ 1000 times a gradient of order 1 would throw
x0 to the clip boundary of the data range at every step, so the gradient is clipped element-wise at
``guide_max_step / alpha`` *before* scaling: no entry of the normalised plan moves more than ``guide_max_step``
(default 0.1, i.e. 5% of the [-1, 1] data range) per denoising step, at most ``K * guide_max_step`` over a plan.
Alpha sets the gain of small gradients, ``guide_max_step`` the saturation (with the adaptive term scales the
gradients are large and the cap is what binds). ``scale_by_variance=True`` multiplies the step by the posterior
variance ``Sigma_i`` of the paper's Eq. 5 (0.99 at the first of 20 steps, 0.006 at the last); it is off by default
because on x0 guidance the late steps are the ones that persist (the scheduler's x0 coefficient grows to 1 while
Sigma shrinks to ~0), so the Sigma-weighted step had no measurable effect on the toy task of the tests.
``guide_max_step=None`` disables the clip (``guide_clip_grad_norm`` can then bound the per-item L2 norm).
The per-entry clip acts like a sign step: every entry with a non-zero gradient moves by the full cap, so on the door
the planned actions (whose only gradient is the small dynamics term) move as far as the hinge does.
``guide_max_norm`` instead caps the L2 norm of the whole step per plan and keeps its direction, and
``guide_target="mean"`` takes the gradient at the reverse step's posterior mean and adds it there (Eq. 5 as the
paper writes it). Both are measured on held-out door goals in ``results/cpu/README.md``; neither made the plans
follow the goal at the CPU training budget, so the defaults stay.

Further sampling options, all off by default (their effect on held-out door goals: results/cpu/guidance_law/):
``consistent_encodings`` moves every state entry that the task derives from the guided quantity with it after each
guide step (``problem.extras["derive_encodings"]``: the door's handle position, palm - handle and open flag follow
the hinge and latch through the door's geometry); ``factor_measure="clean"`` measures the adaptive factors on a
plan's last denoising step, and a contact-gated term's only once its phase is on, instead of on the first
evaluation; ``object_delta=None`` gives the object-change penalty the task's free band
(``problem.extras["object_free_change"]``); ``action_projection_steps`` replaces the planned actions by those that
make the learned dynamics model reproduce the planned states (``methods.dynamics.dynamics_consistent_actions``).

Variants (``guide`` and friends; see ``VARIANTS``, and ``methods.registry``)
---------------------------------------------------------------------------
``guide="interaction"`` the full dual-phase composition (``interaction_spec``), ``"goal"`` the task's goal energy
as Diffuser's basic goal guidance, ``"naive"`` the goal energy with gradient on the object state only, ``"none"``
unguided, ``"inpaint"`` the goal dims fixed at the final step (trained with the same inpainting, no guidance).
``dynamics_guide`` adds the dynamics term. A user guidance file (``guide_file``, or ``plan(..., guide=...)``)
replaces the composed guide.

Adaptive scales are cached per planning episode: call ``reset()`` at the start of each episode (a change of batch
size also resets them).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar

import torch

from methods.backbone import Guidance, GuideContext, Normalizer, PureReward
from methods.backbone.hooks import GUIDE_TARGETS
from methods.backbone import make_loss_weights
from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.common import (
    NamedWindows,
    StateDiffusionPlanner,
    actions_from_states,
    batch_inputs,
    episode_rows,
    fit_normalizer,
    goal_inpaint_entry,
    inverse_dynamics_loss,
    model_device,
    normalize_inpaint_values,
    physical_plan,
    plan_info,
    resolve_horizon,
)
from methods.dynamics import DynamicsModel, dynamics_consistent_actions
from methods.guidance import ComposedGuide, TrajectoryView, UserGuide, goal_spec, interaction_spec, load_guide_file
from methods.planner import DiffusionInputs, DiffusionPlanner, DiffusionPlannerConfig

__all__ = ["DexHandDiff", "DexHandDiffConfig", "DexHandDiffParts", "GUIDES", "StateDexHandDiff", "VARIANTS"]

GUIDES = ("interaction", "goal", "naive", "none", "inpaint")

# id -> config overrides; methods.registry has one register(...) line per id with these values.
# Paper ablation table (door, "same training checkpoint"): columns Goal / Dynamics guide / Joint S&A / Interact.
VARIANTS: dict[str, dict[str, Any]] = {
    "dexhanddiff": {},  # all four
    "dexhanddiff_disc": {"guide": "inpaint", "dynamics_guide": False},  # door table "-disc."
    "noguide": {"joint": False, "guide": "none", "dynamics_guide": False},  # row No-guide: none of the four
    "dyn_guide": {"joint": False, "guide": "goal", "dynamics_guide": True},  # row Dyn-guide: goal + dynamics
    "joint_sa": {"guide": "goal", "dynamics_guide": False},  # row Joint S&A: goal + joint
    "dyn_joint": {"guide": "goal", "dynamics_guide": True},  # row Dyn+Joint: goal + dynamics + joint
    "naive_guide": {"guide": "naive", "dynamics_guide": False},  # LLM table "Naive Guide"
}


@dataclass(frozen=True)
class DexHandDiffConfig(DiffusionPlannerConfig):
    plan_horizon: int | None = None  # sampling horizon (None: training horizon); the paper: 8 door/block, 32 else
    joint: bool = True  # diffuse [a, s]; False: states only + inverse dynamics
    # ---- guidance
    guide: str = "interaction"
    dynamics_guide: bool = True
    soft_goal: bool = False  # the paper's soft goals (interpolated targets) instead of problem.goal_energy
    align_phase: str = "always"  # "pre": alignment only before contact (the paper's case equation)
    phase_width: float = 0.02  # m, softness of the contact mask
    object_delta: float | None = 0.0  # delta_2 of the object-change penalty (None: the task's free band)
    finger_delta: float = 0.01  # delta_3 of the active-finger term (rad per step)
    adaptive_scale: bool = True  # the paper's per-term adaptive scaling factors (cached per episode)
    factor_measure: str = "first"  # when they are measured: "first" evaluation or a "clean" plan (compose.GuideSpec)
    # move every state entry that encodes the guided quantity with it (problem.extras["derive_encodings"], e.g. the
    # door's handle position, palm - handle and open flag with the hinge)
    consistent_encodings: bool = False
    term_weights: tuple[tuple[str, float], ...] = ()  # e.g. (("align", 2.0),)
    guidance_scale: float | None = None  # alpha; None: problem.guidance_scale
    scale_by_variance: bool = False  # the Sigma of Eq. 5 (see the module docstring for why it is off)
    guide_target: str = "x0"  # "x0" (the predicted clean plan), "mean" (Eq. 5's posterior mean) or "x_t"
    guide_max_step: float | None = 0.1  # per-entry cap of one guidance step, in normalised units
    guide_max_norm: float | None = None  # cap of the L2 norm of one guidance step per plan (keeps its direction)
    guide_clip_grad_norm: float | None = None
    n_guide_steps: int = 1
    stop_grad_timestep: int = 0
    guide_file: str | None = None  # a user guidance file replacing the composed guide
    # after sampling, the planned actions are refined so the learned dynamics model reproduces the planned states
    # (joint model only; 0 = off): Adam steps on the actions, states fixed (methods.dynamics)
    action_projection_steps: int = 0
    action_projection_lr: float = 0.05
    # ---- training
    action_weight: float = 10.0  # Diffuser's loss weight of the first action (joint only)
    loss_discount: float = 1.0
    dynamics_hidden: int = 512
    dynamics_loss_weight: float = 1.0
    consistency_loss_weight: float = 0.1
    inv_dyn_hidden: int = 512
    inv_dyn_weight: float = 1.0
    clip_actions: bool = True  # clamp planned actions to the data range (limits normaliser)

    SAMPLING_FIELDS: ClassVar[tuple[str, ...]] = (
        "plan_horizon", "guide", "dynamics_guide", "soft_goal", "align_phase", "phase_width", "object_delta",
        "finger_delta", "adaptive_scale", "term_weights", "guidance_scale", "scale_by_variance", "guide_target",
        "guide_max_step", "guide_max_norm", "guide_clip_grad_norm", "n_guide_steps", "stop_grad_timestep",
        "guide_file", "clip_actions", "action_projection_steps", "action_projection_lr", "factor_measure",
        "consistent_encodings")

    # sampling fields added after cells were stored, with the value that reproduces the behaviour from before
    # (bench.sweep.sampling_settings leaves them out of a cell key at that value)
    KEY_OMIT_AT: ClassVar[dict[str, Any]] = {"guide_target": "x0", "guide_max_norm": None,
                                             "action_projection_steps": 0, "action_projection_lr": 0.05,
                                             "factor_measure": "first", "consistent_encodings": False}

    def training_identity(self) -> dict:
        d = super().training_identity()
        d["goal_inpaint_training"] = self.guide == "inpaint"  # "-disc." learns with the goal dims inpainted
        return d

    def __post_init__(self):
        if self.guide not in GUIDES:
            raise ValueError(f"guide must be one of {', '.join(GUIDES)}, got {self.guide!r}")
        if self.align_phase not in ("always", "pre"):
            raise ValueError(f"align_phase must be 'always' or 'pre', got {self.align_phase!r}")
        if self.plan_horizon is not None and self.plan_horizon < 2:
            raise ValueError(f"plan_horizon must be >= 2, got {self.plan_horizon}")
        if self.guide_max_step is not None and self.guide_max_step <= 0:
            raise ValueError(f"guide_max_step must be positive or None, got {self.guide_max_step}")
        if self.guide_max_norm is not None and self.guide_max_norm <= 0:
            raise ValueError(f"guide_max_norm must be positive or None, got {self.guide_max_norm}")
        if self.factor_measure not in ("first", "clean"):
            raise ValueError(f"factor_measure must be 'first' or 'clean', got {self.factor_measure!r}")
        if self.action_projection_steps < 0:
            raise ValueError(f"action_projection_steps must be >= 0, got {self.action_projection_steps}")
        if self.guide_target not in GUIDE_TARGETS:
            raise ValueError(f"guide_target must be one of {', '.join(GUIDE_TARGETS)}, got {self.guide_target!r}")


class DexHandDiffParts:
    """What every DexHandDiff variant has beside its diffusion backbone: the dynamics model (trained in the loss,
    the guide's dynamics energy), the composed guide or a user guidance file, the loss and the guided sampling.
    ``DexHandDiff`` (joint S&A) and ``StateDexHandDiff`` (states only, ``StateDiffusionPlanner``'s backbone) add it
    to their backbone."""

    method_id = "dexhanddiff"  # both variants: one family of checkpoint keys
    accepts_guide_file = True
    Config = DexHandDiffConfig
    predicts_states = True

    def _init_dims(self, problem: PlanningProblem) -> None:
        s_dim, a_dim = problem.obs_dim, problem.action_dim
        self.state_dim, self.action_dim = s_dim, a_dim
        self.transition_dim = a_dim + s_dim if self.config.joint else s_dim
        self.state_slice = slice(a_dim, a_dim + s_dim) if self.config.joint else slice(0, s_dim)

    def build_diffusion(self, transition_dim: int, loss_weights: torch.Tensor, **kwargs):
        """The backbone's diffusion model, then the dynamics model right after it: its initial weights draw from
        the seeded RNG there and its parameters follow the diffusion's (the order the saved optimiser states
        index)."""
        self.diffusion = super().build_diffusion(transition_dim, loss_weights, **kwargs)
        self.dynamics = DynamicsModel(self.state_dim, self.action_dim, self.config.dynamics_hidden)
        return self.diffusion

    def _init_guidance(self, problem: PlanningProblem) -> None:
        config = self.config
        self._last_pred_x0: torch.Tensor | None = None
        if config.consistency_loss_weight and config.joint:
            self.diffusion.extra_losses.append(self._capture_pred_x0)
        self.goal_dims: list[int] = []
        if config.guide == "inpaint":
            dims, _ = problem.goal_inpaint(torch.zeros(1, problem.goal_dim))
            self.goal_dims = [int(d) for d in dims]
            if not self.goal_dims:
                raise ValueError(f"task {problem.task_id}: goal_inpaint names no state dims to inpaint")
        self.composed = self._build_composed()
        self.user_guide: UserGuide | None = None
        if config.guide_file:
            self.set_guide(config.guide_file)
        self._guide_batch: int | None = None

    # ---- guides -----------------------------------------------------------------------------------------------
    def _build_composed(self) -> ComposedGuide | None:
        c = self.config
        weights = dict(c.term_weights)
        if c.guide == "interaction":
            spec = interaction_spec(self.problem, dynamics=c.dynamics_guide, soft_goal=c.soft_goal,
                                    align_phase=c.align_phase, object_delta=c.object_delta,
                                    finger_delta=c.finger_delta, adaptive=c.adaptive_scale,
                                    phase_width=c.phase_width, weights=weights, measure=c.factor_measure)
        elif c.guide in ("goal", "naive"):
            spec = goal_spec(dynamics=c.dynamics_guide, object_only=c.guide == "naive", adaptive=c.adaptive_scale,
                             weights=weights, measure=c.factor_measure)
        else:
            return None
        return ComposedGuide(spec, self.problem)

    def set_guide(self, guide: str | Path | UserGuide | None) -> None:
        """Replace the composed guidance by a user guidance file (checked, loaded, validated); None restores it."""
        if guide is None:
            self.user_guide = None
            return
        if not isinstance(guide, UserGuide):
            guide = load_guide_file(guide)
        self.user_guide = self._bind_user(guide)

    def _bind_user(self, guide: UserGuide) -> UserGuide:
        sn, an = self.state_normalizer, self.action_normalizer
        guide.bind(self.problem, unnormalize_obs=sn.unnormalize, unnormalize_actions=an.unnormalize,
                   normalize_obs=sn.normalize, normalize_actions=an.normalize)
        if guide.validated_for != self.problem.task_id:
            guide.validate(self.problem, horizon=8, dyn_model=self._dyn_fn, device=model_device(self))
        return guide

    def reset(self) -> None:
        """A new planning episode: forget the adaptive scaling factors."""
        if self.composed is not None:
            self.composed.reset()
        if self.user_guide is not None:
            self.user_guide.reset()
        self._guide_batch = None

    def _dyn_fn(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.dynamics(s, a)

    # ---- training ---------------------------------------------------------------------------------------------
    def _x(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.cat([a, s], dim=-1) if self.config.joint else s

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.config.joint:
            return x[..., self.state_slice], x[..., : self.action_dim]
        return x, None

    def _frozen_dynamics(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        was = self.dynamics.training
        self.dynamics.eval()
        try:
            params = {k: v.detach() for k, v in self.dynamics.named_parameters()}
            return torch.func.functional_call(self.dynamics, params, (s, a))
        finally:
            self.dynamics.train(was)

    def loss(self, batch):
        c = self.config
        s, a, valid = batch["s"], batch["a"], batch["valid"]
        d = self.diffusion_inputs(batch)
        total, logs = self.diffusion.compute_loss(d.x0, d.cond, d.inpaint, batch=batch)
        logs = dict(logs)
        mask = valid[:, :-1].to(s.dtype)
        denom = (mask.sum() * s.shape[-1]).clamp_min(1.0)
        pred = self.dynamics(s[:, :-1], a[:, :-1])
        dyn = (((pred - s[:, 1:]) ** 2) * mask).sum() / denom
        total = total + c.dynamics_loss_weight * dyn
        logs["dynamics_loss"] = dyn.detach()
        if self.inv_dyn is not None:
            inv = inverse_dynamics_loss(self.inv_dyn, s, a, valid)
            total = total + c.inv_dyn_weight * inv
            logs["inverse_dynamics_loss"] = inv.detach()
        if c.consistency_loss_weight and c.joint:
            px0, self._last_pred_x0 = self._last_pred_x0, None  # the denoiser's x0 prediction of this batch
            ps, pa = self._split(px0)
            cons = (((self._frozen_dynamics(ps[:, :-1], pa[:, :-1]) - ps[:, 1:]) ** 2) * mask).sum() / denom
            total = total + c.consistency_loss_weight * cons
            logs["consistency_loss"] = cons.detach()
        logs["loss"] = total.detach()
        return total, logs

    def _capture_pred_x0(self, ctx) -> dict:
        """``extra_losses`` hook of the diffusion loss: keeps the denoiser's x0 prediction for the consistency
        term (adds no loss itself)."""
        self._last_pred_x0 = ctx.pred_x0
        return {}

    # ---- inference --------------------------------------------------------------------------------------------
    def _view(self, x: torch.Tensor, goal: torch.Tensor) -> TrajectoryView:
        s_n, a_n = self._split(x)
        inferred = False
        if a_n is None and self.inv_dyn is not None and x.shape[1] >= 2:
            a_n, inferred = actions_from_states(self.inv_dyn, s_n), True
        return TrajectoryView(
            problem=self.problem,
            states=self.state_normalizer.unnormalize(s_n),
            actions=None if a_n is None else self.action_normalizer.unnormalize(a_n),
            states_n=s_n, actions_n=a_n, goal=goal, dynamics=self._dyn_fn, actions_inferred=inferred,
        )

    def _user_reward(self, goal: torch.Tensor, user: UserGuide) -> Callable:
        """``Guidance.fn`` of a user guidance file: its reward of the normalised plan (no pure form)."""
        gd, gv = self.problem.goal_inpaint(goal)
        gv_n = normalize_inpaint_values(self.state_normalizer, list(gd), gv.to(goal))

        def fn(x: torch.Tensor, ctx: GuideContext) -> torch.Tensor:
            view = self._view(x, goal)
            return user.call(view.states_n, view.actions_n, self._dyn_fn, goal=goal, goal_normed_dims=list(gd),
                             goal_normed=gv_n, step=ctx.step, num_steps=ctx.num_steps)

        return fn

    def _composed_reward(self, goal: torch.Tensor) -> tuple[Callable, Callable]:
        """``Guidance.fn`` and ``Guidance.pure`` of the composed guide, both from one statement of its reward
        (``reward``: the composed terms of the plan's view under given scaling factors). ``fn`` measures this
        episode's factors (``factors=None``) while some are unset; once all are, ``pure`` gives the same reward as a
        pure function of the plan, the goal and those factors (None until then)."""
        composed = self.composed
        modules = (self.dynamics, self.inv_dyn, self.state_normalizer, self.action_normalizer)
        term_names = tuple(t.name for t in composed.spec.terms)
        settings = (id(composed), repr(composed.spec))  # read once per plan: a plan changes no guide setting

        def reward(x: torch.Tensor, goal: torch.Tensor, factors: dict | None) -> tuple[torch.Tensor, ...]:
            total, terms, m = composed.evaluate(self._view(x, goal), factors)
            return (total, *terms.values(), m)

        def keep(aux: tuple) -> None:  # the per-term rewards and the phase mask, for the plan's info
            composed.last_terms = dict(zip(term_names, aux[:-1]))
            composed.last_mask = aux[-1]

        def fn(x: torch.Tensor, ctx: GuideContext) -> torch.Tensor:
            composed.measuring = ctx.step == ctx.num_steps - 1
            out = reward(x, goal, None)
            keep(tuple(o.detach() for o in out[1:]))
            return out[0]

        def pure(x: torch.Tensor, ctx: GuideContext) -> PureReward | None:
            fixed = composed.fixed_factors(x.shape[0])
            if fixed is None:
                return None
            names = tuple(fixed)

            def evaluate(x, goal, *factors):
                return reward(x, goal, dict(zip(names, factors)))

            return PureReward(evaluate, (goal, *fixed.values()), key=(*settings, names),
                              modules=modules, on_aux=keep)

        return fn, pure

    def make_guidance(self, goal: torch.Tensor, user: UserGuide | None = None) -> Guidance | None:
        """The backbone ``Guidance`` for a batch of goals (None when this configuration does not guide), for one
        plan."""
        if user is None and self.composed is None:
            return None
        c = self.config
        alpha = float(self.problem.guidance_scale if c.guidance_scale is None else c.guidance_scale)
        fn, pure = (self._user_reward(goal, user), None) if user is not None else self._composed_reward(goal)
        return Guidance(
            fn=fn, pure=pure, scale=alpha,
            target=c.guide_target,
            n_steps=c.n_guide_steps,
            scale_by_variance=c.scale_by_variance,
            clip_grad_value=None if c.guide_max_step is None else c.guide_max_step / alpha,
            clip_grad_norm=c.guide_clip_grad_norm, stop_grad_timestep=c.stop_grad_timestep,
            max_step_norm=c.guide_max_norm, post_step=self._encoding_step() if c.consistent_encodings else None,
        )

    def _encoding_step(self) -> Callable | None:
        """``Guidance.post_step`` moving every state entry that encodes a guided quantity with it: each entry the
        task derives from others (``problem.extras["derive_encodings"](states, ref)``, physical units, ``ref`` the
        current observation) changes by the change of its derived value; every other entry keeps its step."""
        derive = (self.problem.extras or {}).get("derive_encodings")
        if derive is None:
            return None
        sl, sn = self.state_slice, self.state_normalizer

        def post(x_old: torch.Tensor, x_new: torch.Tensor) -> torch.Tensor:
            old, new = sn.unnormalize(x_old[..., sl]), sn.unnormalize(x_new[..., sl])
            ref = old[:, 0]
            delta = sn.normalize(derive(new, ref)) - sn.normalize(derive(old, ref))
            out = x_new.clone()
            out[..., sl] = x_old[..., sl] + delta
            return out

        return post

    @torch.no_grad()
    def plan(self, obs, goal, *, history=None, sampler: str = "ddpm", steps: int | None = None,
             generator: torch.Generator | None = None, horizon: int | None = None,
             guide: str | Path | UserGuide | None = None) -> Plan:
        c = self.config
        dev = model_device(self)
        out_device = obs.device if isinstance(obs, torch.Tensor) else None  # Plan tensors go back to the caller's
        obs, goal = batch_inputs(obs, goal, self.problem, dev)
        b = obs.shape[0]
        h = resolve_horizon(horizon, c.plan_horizon, c.horizon, self.diffusion.model)
        user = self.user_guide
        if guide is not None:
            user = self._bind_user(guide if isinstance(guide, UserGuide) else load_guide_file(guide))
        if self._guide_batch is not None and self._guide_batch != b:
            self.reset()
        self._guide_batch = b
        was_training = self.training
        switch = was_training or any(m.training for m in self.modules())
        if switch:  # (train()/eval() set every submodule's flag: skip them when all are in eval mode already)
            self.eval()
        try:
            s0 = self.state_normalizer.normalize(obs)
            inpaint: dict = {0: (self.state_slice, s0)}
            exact = [(0, list(range(self.state_dim)), obs)]
            if c.guide == "inpaint":
                inpaint[h - 1], goal_exact = goal_inpaint_entry(self.problem, self.state_normalizer, goal, obs,
                                                                h - 1, offset=self.state_slice.start)
                exact.append(goal_exact)
            guidance = None if c.guide == "inpaint" and user is None else self.make_guidance(goal, user)
            out = self.diffusion.sample(b, h, sampler=sampler, num_inference_steps=steps, generator=generator,
                                        inpaint=inpaint, guide=guidance, device=dev)
            traj = out.trajectory
            s_n, a_n = self._split(traj)
            if a_n is None:
                a_n = actions_from_states(self.inv_dyn, s_n)
            elif c.action_projection_steps:
                a_n = dynamics_consistent_actions(
                    self.dynamics, s_n, a_n, steps=c.action_projection_steps, lr=c.action_projection_lr,
                    bound=1.0 if c.clip_actions and self.action_normalizer.mode_name == "limits" else None)
            actions, states = physical_plan(self.state_normalizer, self.action_normalizer, s_n, a_n, exact,
                                            clip=c.clip_actions)
            info: dict[str, Any] = plan_info(
                self, sampler=sampler, steps=steps, horizon=h, n_valid_actions=h if c.joint else h - 1,
                guide="file:" + user.filename if user is not None else c.guide,
                goal_reward=self.problem.goal_energy(states, goal).detach(),
                guide_values=torch.stack(out.guide_values) if out.guide_values else None)
            if user is None and self.composed is not None:
                view = self._view(traj, goal)
                info["phase_mask"] = self.composed.mask(view)
                info["guide_terms"] = dict(self.composed.last_terms)
                info["scaling_factors"] = {k: v.clone() for k, v in self.composed.scaling_factors.items()}
            elif user is not None:
                info["scaling_factors"] = dict(user.self_obj.scaling_factors)
        finally:
            if switch:
                self.train(was_training)
        if out_device is not None:
            actions, states = actions.to(out_device), states.to(out_device)
        return Plan(actions=actions, states=states, info=info)


class DexHandDiff(DexHandDiffParts, DiffusionPlanner):
    """DexHandDiff on the joint transition ``[a_t, s_t]`` (``joint=True``). Built with ``joint=False`` (the
    state-only ablations) it is a ``StateDexHandDiff``: one registered class for every variant."""

    def __new__(cls, config: DexHandDiffConfig | None = None, *args, **kwargs):
        if cls is DexHandDiff and config is not None and not config.joint:
            return StateDexHandDiff(config, *args, **kwargs)  # (not a DexHandDiff: __init__ is not run again)
        return super().__new__(cls)

    def __init__(self, config: DexHandDiffConfig, problem: PlanningProblem):
        if not config.joint:
            raise ValueError(f"{type(self).__name__} is the joint S&A model; joint=False is StateDexHandDiff")
        super().__init__(config, problem)
        self._init_dims(problem)
        a_dim = problem.action_dim
        self.state_normalizer = Normalizer(self.state_dim, config.normalizer)
        self.action_normalizer = Normalizer(a_dim, config.normalizer)
        self.diffusion = self.build_diffusion(  # (and the dynamics model)
            self.transition_dim,
            make_loss_weights(config.horizon, self.transition_dim, action_dim=a_dim, action_weight=config.action_weight,
                              discount=config.loss_discount))
        self.inv_dyn = None
        self._init_guidance(problem)

    def fit_normalizers(self, data: EpisodeBatch) -> None:
        mode = self.config.normalizer
        self.state_normalizer.load_state_dict(fit_normalizer(data.observations, mode).state_dict())
        self.action_normalizer.load_state_dict(fit_normalizer(data.actions, mode).state_dict())

    def training_data(self, data: EpisodeBatch, device="cpu") -> NamedWindows:
        rows = episode_rows(data)
        cols = {
            "s": [self.state_normalizer.normalize(torch.as_tensor(s, dtype=torch.float32)) for s in rows["s"]],
            "a": [self.action_normalizer.normalize(torch.as_tensor(a, dtype=torch.float32)) for a in rows["a"]],
            "valid": rows["valid"],
        }
        return NamedWindows(cols, self.config.horizon, device=device)

    def diffusion_inputs(self, batch) -> DiffusionInputs:
        s, a = batch["s"], batch["a"]
        inpaint = {0: (self.state_slice, s[:, 0])}
        if self.goal_dims:  # "-disc.": the model learns p(tau | s_0, goal dims of the last state)
            inpaint[-1] = ([self.state_slice.start + d for d in self.goal_dims], s[:, -1, self.goal_dims])
        states = tuple(range(self.state_slice.start, self.state_slice.stop))
        actions = tuple(range(self.action_dim)) if self.config.joint else ()
        return DiffusionInputs(self._x(s, a), None, inpaint, states, actions)


class StateDexHandDiff(DexHandDiffParts, StateDiffusionPlanner):
    """DexHandDiff on states alone (``joint=False``: the No-guide and Dyn-guide ablations): ``StateDiffusionPlanner``'s
    backbone (state diffusion with the current state inpainted, Decision Diffuser's inverse dynamics, its
    normalisers and training windows) with the dynamics model, the guides and the loss of every DexHandDiff."""

    def __init__(self, config: DexHandDiffConfig, problem: PlanningProblem):
        if config.joint:
            raise ValueError("StateDexHandDiff is the state-only DexHandDiff (joint=False); joint=True is DexHandDiff")
        super().__init__(config, problem)
        self._init_guidance(problem)

    def build_diffusion(self, transition_dim: int, loss_weights: torch.Tensor, **kwargs):
        self._init_dims(self.problem)
        return super().build_diffusion(transition_dim, loss_weights, **kwargs)

    def train_inpaint(self, batch) -> dict:
        inpaint = super().train_inpaint(batch)
        if self.goal_dims:  # guide="inpaint": the model learns p(tau | s_0, goal dims of the last state)
            inpaint[-1] = (list(self.goal_dims), batch["s"][:, -1, self.goal_dims])
        return inpaint
