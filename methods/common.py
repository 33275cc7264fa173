"""Shared helpers for the planners (baselines and DexHandDiff alike).

Stable API (other planner modules import these; extend, do not change signatures):

* ``NamedWindows(columns, horizon, *, pad=True, device=None, episode_fields=None)``: length-``horizon`` windows of
  per-episode *row* arrays stored side by side under names (``{"s": [...], "a": [...], "valid": [...]}``); indexing
  with a LongTensor gives ``{name: (B, horizon, d)}`` (plus per-episode fields ``{name: (B, ...)}``). It is what
  ``methods.training.train`` samples batches from. Built on ``methods.training.WindowDataset`` (same window starts,
  same end padding by repeating the last row).
* ``episode_rows(data)``: per-episode ``(T + 1)``-row arrays ``s`` (states), ``a`` (actions, last row repeated: the
  final state has no action) and ``valid`` (1 where row ``t`` has a real action *and* a real next state, i.e.
  ``t < T``; 0 on the final row and therefore on all end padding), so transition losses on windows use
  ``valid[:, :-1]`` as their mask.
* ``goal_condition_rows(problem, observations, goal)``: ``problem.goal_condition`` of every row of one episode with
  the episode's goal, ``(T, C)`` float32 (the "difference between the current state and the goal" at every time).
* ``fit_normalizer(rows, mode)``: a ``Normalizer`` fitted on a list of ``(T_i, d)`` arrays/tensors.
* ``resolve_horizon(requested, plan_horizon, train_horizon, unet)``: the sampling horizon (``plan()``'s argument,
  else the config's ``plan_horizon``, else the training horizon), checked against the U-Net (multiples of
  ``2 ** (len(dim_mults) - 1)``).
* ``batch_inputs(obs, goal, problem, device)``: ``(B, S)`` and ``(B, G)`` float32 tensors on ``device`` (accepts
  numpy, unbatched ``(S,)``/``(G,)`` inputs, and a single goal broadcast over the batch).
* ``normalize_inpaint_values(normalizer, dims, values)``: physical values of state dims -> normalised values;
  ``goal_inpaint_entry(...)``: goal inpainting at a plan step, for the sampler and for writing back exactly.
* ``physical_plan(...)`` and ``plan_info(...)``: a sampled plan in physical units (actions clipped, inpainted
  entries exact) and the info every diffusion planner reports.
* ``inverse_dynamics_loss(inv_dyn, states, actions, valid)`` and ``actions_from_states(inv_dyn, states)``:
  Decision Diffuser's ``a_t = f(s_t, s_{t+1})`` on whole windows / planned trajectories (normalised space).
* ``StateDiffusionConfig`` / ``StateDiffusionPlanner``: the shared half of Diffuser and Decision Diffuser (state
  diffusion with the current state inpainted at t = 0, inverse dynamics trained jointly, ``finish_plan``).
* ``problem_env(problem)``: the environment family's name as the problem carries it: ``problem.extras["env"]``
  when set, else the task id's prefix before the first ``_``. Planners know no families: what differs per family
  comes in on the problem (bench.problem fills it from ``bench/tasks/<env>.py``).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from methods.backbone import Normalizer, make_loss_weights
from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.dynamics import InverseDynamics
from methods.planner import DiffusionInputs, DiffusionPlanner, DiffusionPlannerConfig
from methods.training import WindowDataset

__all__ = [
    "NamedWindows",
    "StateDiffusionConfig",
    "StateDiffusionPlanner",
    "actions_from_states",
    "batch_inputs",
    "episode_rows",
    "fit_normalizer",
    "fit_policy_normalizers",
    "goal_condition_rows",
    "goal_inpaint_entry",
    "inverse_dynamics_loss",
    "model_device",
    "normalize_inpaint_values",
    "physical_plan",
    "plan_info",
    "problem_env",
    "resolve_horizon",
]


# ---------------------------------------------------------------------------------------------------------------
# Training data
# ---------------------------------------------------------------------------------------------------------------
def _as_tensor(x: Any) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=torch.float32)


class NamedWindows:
    """Windows over several per-row columns of the same episodes, returned as a dict of named tensors.

    ``columns[name][i]`` is episode ``i``'s ``(T_i, d_name)`` array; every column of one episode has the same
    ``T_i``. The columns are concatenated into one ``WindowDataset`` (one gather per batch) and split again.
    """

    def __init__(
        self,
        columns: Mapping[str, Sequence[Any]],
        horizon: int,
        *,
        pad: bool = True,
        device=None,
        episode_fields: Mapping[str, Any] | None = None,
    ):
        if not columns:
            raise ValueError("no columns")
        names = list(columns)
        n_eps = {len(columns[n]) for n in names}
        if len(n_eps) != 1:
            counts = {n: len(columns[n]) for n in names}
            raise ValueError(f"columns have different episode counts: {counts}")
        self.slices: dict[str, slice] = {}
        start = 0
        per_episode: list[list[torch.Tensor]] = [[] for _ in range(n_eps.pop())]
        for name in names:
            dims = set()
            for i, arr in enumerate(columns[name]):
                t = _as_tensor(arr)
                if t.ndim != 2:
                    raise ValueError(f"column {name!r}, episode {i}: expected a (T, d) array, got {tuple(t.shape)}")
                dims.add(t.shape[1])
                per_episode[i].append(t)
            if len(dims) != 1:
                raise ValueError(f"column {name!r} has rows of different widths {sorted(dims)}")
            d = dims.pop()
            self.slices[name] = slice(start, start + d)
            start += d
        for i, parts in enumerate(per_episode):
            if len({len(p) for p in parts}) != 1:
                lengths = {n: len(p) for n, p in zip(names, parts)}
                raise ValueError(f"episode {i}: columns have different lengths {lengths}")
        self.data = WindowDataset(
            [torch.cat(parts, dim=1) for parts in per_episode], horizon, pad=pad, device=device,
            episode_fields=episode_fields,
        )
        self.horizon = int(horizon)

    @property
    def device(self) -> torch.device:
        return self.data.device

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, idx) -> dict[str, torch.Tensor]:
        item = self.data[idx]
        if isinstance(item, torch.Tensor):
            x, extra = item, {}
        else:
            x, extra = item["x"], {k: v for k, v in item.items() if k != "x"}
        return {**{name: x[..., sl] for name, sl in self.slices.items()}, **extra}


def episode_rows(data: EpisodeBatch) -> dict[str, list[np.ndarray]]:
    """Per-episode ``(T + 1)``-row columns ``s``, ``a`` (last action repeated on the final row) and ``valid``."""
    s_list, a_list, v_list = [], [], []
    for obs, act in zip(data.observations, data.actions):
        obs = np.asarray(obs, dtype=np.float32)
        act = np.asarray(act, dtype=np.float32)
        if len(act) == 0:
            raise ValueError("an episode with no actions cannot train a planner")
        s_list.append(obs)
        a_list.append(np.concatenate([act, act[-1:]], axis=0))
        valid = np.ones((len(obs), 1), np.float32)
        valid[-1] = 0.0
        v_list.append(valid)
    return {"s": s_list, "a": a_list, "valid": v_list}


@torch.no_grad()
def goal_condition_rows(problem: PlanningProblem, observations: Any, goal: Any) -> torch.Tensor:
    """``problem.goal_condition(o_t, g)`` for every row ``o_t`` of one episode: ``(T, C)`` float32 on the CPU."""
    obs = _as_tensor(observations)
    g = _as_tensor(goal).reshape(1, -1).expand(len(obs), -1)
    cond = problem.goal_condition(obs, g)
    if cond.shape != (len(obs), problem.cond_dim):
        raise ValueError(
            f"problem.goal_condition returned {tuple(cond.shape)}, expected ({len(obs)}, {problem.cond_dim})"
        )
    return cond.detach().to("cpu", torch.float32)


def fit_normalizer(rows: Sequence[Any], mode: str = "limits") -> Normalizer:
    """A ``Normalizer`` fitted on the concatenation of ``rows`` (a list of ``(T_i, d)`` arrays or tensors)."""
    return Normalizer.fit(torch.cat([_as_tensor(r) for r in rows]), mode=mode)


# ---------------------------------------------------------------------------------------------------------------
# Inference helpers
# ---------------------------------------------------------------------------------------------------------------
def model_device(module: nn.Module) -> torch.device:
    return next(module.parameters()).device


def batch_inputs(obs: Any, goal: Any, problem: PlanningProblem, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Current observations ``(B, S)`` and goals ``(B, G)`` as float32 tensors on ``device``."""
    obs = _as_tensor(obs).to(device)
    goal = _as_tensor(goal).to(device)
    if obs.ndim == 1:
        obs = obs[None]
    if goal.ndim == 1:
        goal = goal[None]
    if obs.ndim != 2 or obs.shape[1] != problem.obs_dim:
        raise ValueError(f"obs must be (B, {problem.obs_dim}), got {tuple(obs.shape)}")
    if goal.ndim != 2 or goal.shape[1] != problem.goal_dim:
        raise ValueError(f"goal must be (B, {problem.goal_dim}), got {tuple(goal.shape)}")
    if goal.shape[0] == 1 and obs.shape[0] > 1:
        goal = goal.expand(obs.shape[0], -1)
    if goal.shape[0] != obs.shape[0]:
        raise ValueError(f"{obs.shape[0]} observations but {goal.shape[0]} goals")
    return obs, goal


def resolve_horizon(requested: int | None, plan_horizon: int | None, train_horizon: int, unet) -> int:
    """``requested`` (plan()'s argument) > ``plan_horizon`` (config) > ``train_horizon``; checked by the U-Net."""
    h = int(requested if requested is not None else plan_horizon if plan_horizon is not None else train_horizon)
    if hasattr(unet, "check_horizon"):
        unet.check_horizon(h)
    return h


def normalize_inpaint_values(normalizer: Normalizer, dims: Sequence[int], values: torch.Tensor) -> torch.Tensor:
    """Physical values ``(B, k)`` of state dims ``dims`` -> normalised values (same per-dim affine map)."""
    idx = torch.as_tensor(list(dims), dtype=torch.long, device=normalizer.offset.device)
    offset = normalizer.offset[idx].to(values.device, values.dtype)
    scale = normalizer.scale[idx].to(values.device, values.dtype)
    return (values - offset) / scale


def fit_policy_normalizers(planner, data: EpisodeBatch) -> None:
    """Fit ``planner.obs_normalizer``, ``action_normalizer`` and ``cond_normalizer`` (the goal condition at every
    step that acts) on the training episodes: the normalisers of planners that act from observation + goal."""
    mode = planner.config.normalizer
    planner.obs_normalizer.load_state_dict(fit_normalizer(data.observations, mode).state_dict())
    planner.action_normalizer.load_state_dict(fit_normalizer(data.actions, mode).state_dict())
    conds = [goal_condition_rows(planner.problem, np.asarray(o)[:-1], g) for o, g in zip(data.observations, data.goals)]
    planner.cond_normalizer.load_state_dict(fit_normalizer(conds, mode).state_dict())


def goal_inpaint_entry(problem: PlanningProblem, normalizer: Normalizer, goal: torch.Tensor, like: torch.Tensor,
                       t: int, offset: int = 0):
    """Goal inpainting at plan step ``t``: ``(dims + offset, normalised values)`` for the sampler's ``inpaint`` and
    ``(t, dims, physical values)`` for `physical_plan` to write back exactly. ``offset``: where the state starts in
    the diffused transition (after the actions in a joint one)."""
    dims, values = problem.goal_inpaint(goal)
    dims = [int(d) for d in dims]
    values = values.to(like.device, like.dtype).reshape(like.shape[0], len(dims))
    return ([offset + d for d in dims], normalize_inpaint_values(normalizer, dims, values)), (t, dims, values)


def physical_plan(state_normalizer: Normalizer, action_normalizer: Normalizer, states: torch.Tensor,
                  actions: torch.Tensor, exact: Sequence[tuple[int, Sequence[int], torch.Tensor]] = (),
                  clip: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised planned ``(states, actions)`` -> physical ``(actions, states)``. ``clip``: actions clamped to the
    data range first (limits normalisers only). Each ``exact`` ``(t, dims, physical values)`` (the current state,
    an inpainted goal) is written back in physical units, so it holds bit for bit despite normalisation round-off."""
    if clip and action_normalizer.mode_name == "limits":
        actions = actions.clamp(-1.0, 1.0)
    out_actions = action_normalizer.unnormalize(actions)
    out_states = state_normalizer.unnormalize(states).clone()
    for t, dims, values in exact:
        out_states[:, t, list(dims)] = values.to(out_states.dtype)
    return out_actions, out_states


def plan_info(planner, *, sampler: str, steps: int | None, horizon: int, n_valid_actions: int, **extra) -> dict:
    """The `Plan.info` fields every diffusion planner reports, then ``extra``."""
    return {"method_id": planner.method_id, "sampler": sampler,
            "steps": planner.config.n_diffusion_steps if steps is None else int(steps), "horizon": horizon,
            "n_action_steps": None, "n_valid_actions": n_valid_actions, **extra}


def inverse_dynamics_loss(
    inv_dyn: nn.Module, states: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor,
) -> torch.Tensor:
    """Masked MSE of ``inv_dyn(s_t, s_{t+1})`` against ``a_t`` over the windows' transitions (normalised space).

    ``states`` (B, H, S), ``actions`` (B, H, A), ``valid`` (B, H, 1) from ``episode_rows``; transition ``t`` counts
    when ``valid[:, t]`` is 1 (a real action followed by a real state)."""
    pred = inv_dyn(states[:, :-1], states[:, 1:])
    mask = valid[:, :-1].to(pred.dtype)
    err = ((pred - actions[:, :-1]) ** 2) * mask
    return err.sum() / (mask.sum() * actions.shape[-1]).clamp_min(1.0)


def actions_from_states(inv_dyn: nn.Module, states: torch.Tensor) -> torch.Tensor:
    """``a_t = inv_dyn(s_t, s_{t+1})`` for t < H-1 of planned trajectories ``(B, H, S)`` -> ``(B, H, A)``
    (normalised); the last action, which has no successor state, repeats ``a_{H-2}`` (so the layout matches
    ``Plan``: ``states[:, k]`` follows ``actions[:, :k]``, and only ``H - 1`` actions are backed by states)."""
    if states.shape[1] < 2:
        raise ValueError("need at least two planned states to infer an action")
    a = inv_dyn(states[:, :-1], states[:, 1:])
    return torch.cat([a, a[:, -1:]], dim=1)


def problem_env(problem: PlanningProblem) -> str:
    """Environment family of a problem: ``extras["env"]`` first, else the task-id prefix."""
    env = problem.extras.get("env") if problem.extras else None
    if env:
        return str(env).lower()
    return problem.task_id.split("_", 1)[0].split("@", 1)[0].lower()


# ---------------------------------------------------------------------------------------------------------------
# State diffusion + inverse dynamics (the shared half of Diffuser and Decision Diffuser)
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateDiffusionConfig(DiffusionPlannerConfig):
    """Fields of planners that diffuse over states ``tau = (s_0 .. s_{H-1})`` and infer actions by inverse dynamics."""

    plan_horizon: int | None = None  # sampling horizon (None: the training horizon); plan(horizon=...) overrides
    inv_dyn_hidden: int = 512  # InverseDynamics MLP width (the paper's 512; DD's repo uses 256)
    inv_dyn_weight: float = 1.0  # loss = diffusion loss + inv_dyn_weight * inverse-dynamics loss
    clip_actions: bool = True  # clamp inferred actions to the data's range (limits normaliser only)
    loss_discount: float = 1.0  # Diffuser's per-timestep loss discount (1 = none)

    def __post_init__(self):
        if self.plan_horizon is not None and self.plan_horizon < 2:
            raise ValueError(f"plan_horizon must be >= 2 (an action needs two states), got {self.plan_horizon}")


class StateDiffusionPlanner(DiffusionPlanner):
    """Diffusion over normalised state trajectories with the current state inpainted at ``t = 0``, plus Decision
    Diffuser's inverse dynamics ``a_t = f(s_t, s_{t+1})``, trained jointly: ``loss = L_diffusion + w L_invdyn``.

    Subclasses choose the condition (``train_condition``), extra training columns (``extra_columns``), extra
    training inpainting (``train_inpaint``) and how ``plan`` steers sampling; ``sample_states`` and ``finish_plan``
    do the rest. Inpainted entries carry no diffusion loss (as Diffuser's ``apply_conditioning`` in training).
    """

    Config = StateDiffusionConfig
    predicts_states = True

    def __init__(self, config: StateDiffusionConfig, problem: PlanningProblem, *, cond_dim: int | None = None,
                 cond_drop_prob: float = 0.0):
        super().__init__(config, problem)
        s_dim, a_dim = problem.obs_dim, problem.action_dim
        self.state_normalizer = Normalizer(s_dim, config.normalizer)
        self.action_normalizer = Normalizer(a_dim, config.normalizer)
        self.diffusion = self.build_diffusion(s_dim, make_loss_weights(config.horizon, s_dim,
                                                                       discount=config.loss_discount),
                                              cond_dim=cond_dim, cond_drop_prob=cond_drop_prob)
        self.inv_dyn = InverseDynamics(s_dim, a_dim, config.inv_dyn_hidden)

    # ---- training -------------------------------------------------------------------------------------------
    def fit_normalizers(self, data: EpisodeBatch) -> None:
        mode = self.config.normalizer
        self.state_normalizer.load_state_dict(fit_normalizer(data.observations, mode).state_dict())
        self.action_normalizer.load_state_dict(fit_normalizer(data.actions, mode).state_dict())

    def extra_columns(self, data: EpisodeBatch) -> dict[str, list]:
        """Hook: more per-row training columns (each episode ``(T + 1, d)``), e.g. Decision Diffuser's condition."""
        return {}

    def training_data(self, data: EpisodeBatch, device="cpu") -> NamedWindows:
        rows = episode_rows(data)
        cols = {
            "s": [self.state_normalizer.normalize(_as_tensor(s)) for s in rows["s"]],
            "a": [self.action_normalizer.normalize(_as_tensor(a)) for a in rows["a"]],
            "valid": rows["valid"],
            **self.extra_columns(data),
        }
        return NamedWindows(cols, self.config.horizon, device=device)

    def train_condition(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        return None

    def train_inpaint(self, batch: Mapping[str, torch.Tensor]) -> dict:
        return {0: batch["s"][:, 0]}

    def diffusion_inputs(self, batch) -> DiffusionInputs:
        states = batch["s"]
        return DiffusionInputs(states, self.train_condition(batch), self.train_inpaint(batch),
                               tuple(range(states.shape[-1])), ())

    def loss(self, batch):
        states = batch["s"]
        d = self.diffusion_inputs(batch)
        total, logs = self.diffusion.compute_loss(d.x0, d.cond, d.inpaint, batch=batch)
        inv = inverse_dynamics_loss(self.inv_dyn, states, batch["a"], batch["valid"])
        total = total + self.config.inv_dyn_weight * inv
        logs = {**logs, "inverse_dynamics_loss": inv.detach(), "loss": total.detach()}
        return total, logs

    # ---- inference ------------------------------------------------------------------------------------------
    def current_state_inpaint(self, obs: torch.Tensor) -> dict:
        """``{0: normalised current state}``: the inpainting every state planner applies."""
        return {0: self.state_normalizer.normalize(obs)}

    def sample_states(self, obs: torch.Tensor, *, horizon: int, sampler: str, steps: int | None,
                      generator: torch.Generator | None, inpaint: dict, **sample_kwargs) -> torch.Tensor:
        """Normalised state trajectories ``(B, horizon, S)`` from the diffusion model."""
        out = self.diffusion.sample(
            obs.shape[0], horizon, sampler=sampler, num_inference_steps=steps, generator=generator,
            inpaint=inpaint, device=obs.device, **sample_kwargs,
        )
        return out.trajectory

    @torch.no_grad()
    def finish_plan(self, traj: torch.Tensor, obs: torch.Tensor, goal: torch.Tensor, *, sampler: str,
                    steps: int | None, exact: Sequence[tuple[int, Sequence[int], torch.Tensor]] = (),
                    out_device=None, **info) -> Plan:
        """Actions by inverse dynamics on the normalised plan, then both unnormalised.

        The current state (and any ``exact`` ``(time, dims, physical values)`` inpainted in normalised space) is
        written back in physical units, so ``states[:, 0] == obs`` bit for bit despite normalisation round-off."""
        a = actions_from_states(self.inv_dyn, traj)
        exact = [(0, range(obs.shape[1]), obs), *exact]
        actions, states = physical_plan(self.state_normalizer, self.action_normalizer, traj, a, exact,
                                        clip=self.config.clip_actions)
        info = plan_info(self, sampler=sampler, steps=steps, horizon=traj.shape[1],
                         n_valid_actions=traj.shape[1] - 1,
                         goal_reward=self.problem.goal_energy(states, goal).detach(), **info)
        dev = out_device if out_device is not None else obs.device
        return Plan(actions=actions.to(dev), states=states.to(dev), info=info)
