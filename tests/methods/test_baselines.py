"""The baseline planners (Diffuser, Diffuser-inpaint, Decision Diffuser, Diffusion Policy, Conditional DP) and the
method registry, on a synthetic 1-D point mass with tiny models."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from methods.base import EpisodeBatch, Plan, PlanningProblem
from methods.checkpoint import CheckpointMeta
from methods.common import NamedWindows, episode_rows, problem_env
from methods.decision_diffuser import DecisionDiffuser
from methods.diffuser import Diffuser
from methods.diffusion_policy import DiffusionPolicy
from methods.registry import (
    METHODS,
    UnknownMethodError,
    build_planner,
    get_method,
    list_methods,
    method_config,
    register,
)
from methods.training import TrainConfig

S, A, G, C = 2, 1, 1, 1  # state (position, velocity), action (velocity command), goal position, goal difference
DT = 0.1
TINY = dict(horizon=8, dim=8, dim_mults=(1, 2), inv_dyn_hidden=32)
TINY_DP = dict(horizon=8, dim=8, dim_mults=(1, 2), n_action_steps=4)
BASELINES = ("diffuser", "diffuser_inpaint", "decision_diffuser", "diffusion_policy")


# ----------------------------------------------------------------------------------------------------------------
# A point mass: s = (p, v), a = velocity command: v' = a, p' = p + DT a; goal: reach position g.
# ----------------------------------------------------------------------------------------------------------------
def goal_energy(states: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    return -((states[..., 0] - goal[:, None, 0]) ** 2).sum(dim=1)


def goal_condition(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    return goal[:, :1] - obs[:, :1]


def goal_inpaint(goal: torch.Tensor):
    return [0], goal[:, :1]


def make_problem(task_id: str = "door_open30", **extras) -> PlanningProblem:
    return PlanningProblem(
        task_id=task_id, obs_dim=S, action_dim=A, goal_dim=G, cond_dim=C,
        fields={"object": (0, 1), "velocity": (1, 2)},
        roles={"object": ("object",), "goal_quantity": ("object",)},
        goal_energy=goal_energy, goal_condition=goal_condition, goal_inpaint=goal_inpaint,
        guidance_scale=50.0, max_episode_steps=20, extras=extras,
    )


def make_episodes(n: int = 24, seed: int = 0) -> EpisodeBatch:
    rng = np.random.default_rng(seed)
    obs, acts, goals = [], [], []
    for _ in range(n):
        t_len = int(rng.integers(12, 20))
        p, g = rng.uniform(-1, 1), rng.uniform(-1, 1)
        s = [np.array([p, 0.0])]
        a_list = []
        for _ in range(t_len):
            a = float(np.clip(2.0 * (g - s[-1][0]) + 0.1 * rng.normal(), -1, 1))
            a_list.append([a])
            s.append(np.array([s[-1][0] + DT * a, a]))
        obs.append(np.array(s, np.float32))
        acts.append(np.array(a_list, np.float32))
        goals.append(np.array([g], np.float32))
    return EpisodeBatch(obs, acts, goals, dataset_id="pointmass-v0", dataset_hash="h0")


def tiny_train(**kw) -> TrainConfig:
    base = dict(steps=20, batch_size=32, lr=1e-3, ema_start_step=5, ema_update_every=5, log_every=10,
                checkpoint_every=1000, progress=False, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def build(method_id: str, seed: int = 0, problem: PlanningProblem | None = None, **kw):
    torch.manual_seed(seed)
    overrides = {**(TINY_DP if method_id == "diffusion_policy" else TINY), **kw}
    return build_planner(method_id, problem or make_problem(), **overrides)


def meta_for(planner) -> CheckpointMeta:
    return CheckpointMeta(planner.method_id, planner.config, "pointmass-v0", "h0", preset="test")


def fit(planner, tmp_path, steps: int = 20, **kw):
    return planner.fit(make_episodes(), tiny_train(steps=steps, **kw), tmp_path / planner.method_id,
                       meta_for(planner))


def inputs(b: int = 4):
    obs = torch.tensor([[-0.8, 0.0], [-0.3, 0.1], [0.2, -0.2], [0.6, 0.0]])[:b]
    goal = torch.tensor([[0.9], [0.8], [-0.7], [-0.9]])[:b]
    return obs, goal


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Every baseline fitted for a few steps (shared by the inference tests)."""
    root = tmp_path_factory.mktemp("trained")
    out = {}
    for mid in BASELINES:
        p = build(mid)
        fit(p, root, steps=30)
        out[mid] = p
    return out


# ----------------------------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------------------------
def test_registry_ids_and_unknown_id_lists_valid_ids():
    ids = [e.id for e in list_methods()]
    for mid in (*BASELINES, "cond_dp"):
        assert mid in ids and mid in METHODS and METHODS[mid].description
    with pytest.raises(UnknownMethodError) as e:
        get_method("difuser")
    assert isinstance(e.value, ValueError)
    for mid in ids:
        assert mid in str(e.value)


def test_registry_variants_are_configs_and_overrides_are_checked():
    assert method_config("diffuser").goal_mode == "guide"
    assert method_config("diffuser_inpaint").goal_mode == "inpaint"
    assert get_method("diffuser").target == get_method("diffuser_inpaint").target
    assert method_config("decision_diffuser").cfg_weight == 1.2
    assert method_config("decision_diffuser").cond_drop_prob == 0.25
    dp = method_config("diffusion_policy")
    assert (dp.horizon, dp.n_obs_steps, dp.n_action_steps, dp.n_diffusion_steps, dp.prediction_type) == (
        16, 2, 8, 20, "sample")
    with pytest.raises(TypeError, match="valid fields"):
        build_planner("diffuser", make_problem(), not_a_field=1)
    p = build("diffuser_inpaint")
    assert isinstance(p, Diffuser) and p.method_id == "diffuser_inpaint" and p.config.goal_mode == "inpaint"


def test_registry_lazy_import_failure_is_local():
    entry = register("_test_missing", "methods.no_such_module:Nothing", "a method whose module does not exist")
    try:
        with pytest.raises(ImportError, match="_test_missing"):
            build_planner("_test_missing", make_problem())
        assert isinstance(build("diffuser"), Diffuser)  # other ids unaffected
    finally:
        METHODS.pop(entry.id)


def test_cond_dp_follows_the_problems_choice():
    # the choice per env family is the bench's (EnvFamily.cond_dp; tests/bench/test_problem.py checks each task)
    for choice, cls, tiny in [("decision_diffuser", DecisionDiffuser, TINY),
                              ("diffusion_policy", DiffusionPolicy, TINY_DP)]:
        p = build_planner("cond_dp", make_problem("custom_task", cond_dp=choice), **tiny)
        assert isinstance(p, cls)
        assert p.method_id == "cond_dp" and p.resolved_method_id == choice
    assert problem_env(make_problem("custom_task", env="pen")) == "pen"  # extras["env"] wins over the task id
    assert problem_env(make_problem("door_open30")) == "door"
    with pytest.raises(ValueError, match="cond_dp"):
        build_planner("cond_dp", make_problem("door_open30"))


# ----------------------------------------------------------------------------------------------------------------
# Data and training
# ----------------------------------------------------------------------------------------------------------------
def test_episode_rows_mark_transitions_valid():
    data = make_episodes(3)
    rows = episode_rows(data)
    ds = NamedWindows(rows, 8)
    batch = ds[torch.arange(len(ds))]
    assert batch["s"].shape[1:] == (8, S) and batch["a"].shape[1:] == (8, A) and batch["valid"].shape[1:] == (8, 1)
    # a valid row's action leads from its state to the next one (the point-mass dynamics)
    v = batch["valid"][:, :-1, 0].bool()
    s, s1, a = batch["s"][:, :-1], batch["s"][:, 1:], batch["a"][:, :-1]
    assert torch.allclose(s1[..., 0][v], (s[..., 0] + DT * a[..., 0])[v], atol=1e-5)
    assert not v.all()  # windows running past an episode's end carry invalid (padded) transitions


@pytest.mark.parametrize("method_id", BASELINES)
def test_each_method_trains_and_plans(method_id, tmp_path):
    p = build(method_id)
    result = fit(p, tmp_path, steps=10, log_every=5)
    assert np.isfinite(result.last_logs["loss"])
    obs, goal = inputs()
    plan = p.plan(obs, goal, generator=gen())
    assert isinstance(plan, Plan)
    h = p.config.horizon
    assert plan.actions.shape == (4, h, A) and torch.isfinite(plan.actions).all()
    if method_id == "diffusion_policy":
        assert plan.states is None and not p.predicts_states
        assert plan.info["n_action_steps"] == 4
    else:
        assert p.predicts_states and plan.states.shape == (4, h, S)
        assert torch.equal(plan.states[:, 0], obs)  # the current state held exactly
        assert plan.info["goal_reward"].shape == (4,)
    # actions in physical units: within (a little beyond) the data's action range, not the normalised one
    lo = min(float(a.min()) for a in make_episodes().actions)
    hi = max(float(a.max()) for a in make_episodes().actions)
    assert float(plan.actions.min()) >= lo - 1e-5 and float(plan.actions.max()) <= hi + 1e-5


def test_diffuser_loss_decreases(tmp_path):
    p = build("diffuser")
    result = fit(p, tmp_path, steps=200, log_every=25)
    rows = [json.loads(line) for line in result.metrics_path.read_text().splitlines()]
    first, last = rows[0], rows[-1]
    assert last["loss"] < 0.5 * first["loss"]
    assert last["inverse_dynamics_loss"] < first["inverse_dynamics_loss"]
    assert last["diffusion_loss"] < first["diffusion_loss"]


def test_inverse_dynamics_trained_jointly(tmp_path):
    p = build("decision_diffuser")
    batch = p.training_data(make_episodes(), "cpu")[torch.arange(8)]
    loss, logs = p.loss(batch)
    assert {"diffusion_loss", "inverse_dynamics_loss", "loss"} <= set(logs)
    loss.backward()
    assert p.inv_dyn.net[0].weight.grad is not None and p.diffusion.model.head[1].weight.grad is not None
    assert torch.allclose(loss, logs["diffusion_loss"] + logs["inverse_dynamics_loss"])


# ----------------------------------------------------------------------------------------------------------------
# Method semantics
# ----------------------------------------------------------------------------------------------------------------
def test_diffuser_guidance_moves_toward_goal(trained):
    p = trained["diffuser"]
    obs, goal = inputs()
    unguided = p.plan(obs, goal, generator=gen(1), guidance_scale=0.0)
    guided = p.plan(obs, goal, generator=gen(1))
    assert guided.info["guidance_scale"] == 50.0 and unguided.info["guidance_scale"] == 0.0
    d_u = (unguided.states[:, 1:, 0] - goal).abs().mean(dim=1)
    d_g = (guided.states[:, 1:, 0] - goal).abs().mean(dim=1)
    assert (d_g < d_u).all(), (d_g, d_u)
    assert (guided.info["goal_reward"] > unguided.info["goal_reward"]).all()
    # the config override takes precedence over the problem's scale
    q = build("diffuser", guidance_scale=7.0)
    assert q.alpha == 7.0 and p.alpha == 50.0


def test_diffuser_inpaint_holds_goal_dims_exactly(trained):
    p = trained["diffuser_inpaint"]
    obs, goal = inputs()
    for h in (8, 16):
        plan = p.plan(obs, goal, generator=gen(2), horizon=h)
        assert torch.equal(plan.states[:, -1, 0], goal[:, 0])
        assert torch.equal(plan.states[:, 0], obs)
        assert plan.info["goal_mode"] == "inpaint"
    # in normalised space the sampler holds the normalised goal exactly; the physical write-back only removes
    # normalisation round-off
    g_norm = (goal[:, 0] - p.state_normalizer.offset[0]) / p.state_normalizer.scale[0]
    inpaint = {**p.current_state_inpaint(obs), -1: ([0], g_norm[:, None])}
    traj = p.diffusion.sample(4, 8, generator=gen(2), inpaint=inpaint).trajectory
    assert torch.equal(traj[:, -1, 0], g_norm)
    plan = p.plan(obs, goal, generator=gen(2))
    assert torch.allclose(p.state_normalizer.unnormalize(traj), plan.states, atol=1e-6)
    unconstrained = p.diffusion.sample(4, 8, generator=gen(2), inpaint=p.current_state_inpaint(obs)).trajectory
    assert not torch.allclose(p.state_normalizer.unnormalize(unconstrained)[:, -1, 0], goal[:, 0], atol=1e-3)


def test_decision_diffuser_cfg_weights(trained):
    p = trained["decision_diffuser"]
    obs, goal = inputs()
    other_goal = -goal
    inpaint = p.current_state_inpaint(obs)
    cond = p.condition(obs, goal)

    uncond = p.diffusion.sample(4, 8, generator=gen(3), inpaint=inpaint).trajectory  # the unconditional model
    w0 = p.plan(obs, goal, generator=gen(3), cfg_weight=0.0)
    assert torch.equal(w0.states[:, 1:], p.state_normalizer.unnormalize(uncond)[:, 1:])
    assert torch.equal(w0.states, p.plan(obs, other_goal, generator=gen(3), cfg_weight=0.0).states)

    condl = p.diffusion.sample(4, 8, generator=gen(3), inpaint=inpaint, cond=cond).trajectory  # conditional
    w1 = p.plan(obs, goal, generator=gen(3), cfg_weight=1.0)
    assert torch.equal(w1.states[:, 1:], p.state_normalizer.unnormalize(condl)[:, 1:])

    w12 = p.plan(obs, goal, generator=gen(3))
    assert w12.info["cfg_weight"] == 1.2
    assert not torch.equal(w12.states, w1.states) and not torch.equal(w12.states, w0.states)
    assert not torch.equal(w1.states, p.plan(obs, other_goal, generator=gen(3), cfg_weight=1.0).states)


def test_decision_diffuser_condition_is_goal_difference_of_each_window(trained):
    p = trained["decision_diffuser"]
    data = make_episodes()
    ds = p.training_data(data, "cpu")
    idx = torch.arange(len(ds))
    batch = ds[idx]
    first = p.state_normalizer.unnormalize(batch["s"][:, 0])
    goals = torch.as_tensor(np.stack(data.goals))[ds.data.episode[idx]]
    expected = p.cond_normalizer.normalize(goal_condition(first, goals))
    assert torch.allclose(batch["cond"][:, 0], expected, atol=1e-5)


def test_diffusion_policy_history(trained):
    p = trained["diffusion_policy"]
    obs, goal = inputs()
    prev = obs - torch.tensor([0.05, 0.0])
    no_hist = p.plan(obs, goal, generator=gen(4))
    repeated = p.plan(obs, goal, generator=gen(4), history=torch.stack([obs, obs], dim=1))
    assert torch.equal(no_hist.actions, repeated.actions)  # no history = the current obs repeated
    short = p.plan(obs, goal, generator=gen(4), history=obs[:, None])
    assert torch.equal(no_hist.actions, short.actions)
    with_prev = p.plan(obs, goal, generator=gen(4), history=torch.stack([prev, prev, obs], dim=1))
    assert not torch.equal(no_hist.actions, with_prev.actions)
    with pytest.raises(ValueError, match="current observation"):
        p.plan(obs, goal, history=torch.stack([obs, prev], dim=1))
    gc = p.global_condition(obs, goal, torch.stack([prev, obs], dim=1))
    assert gc.shape == (4, 2 * S + C)
    assert torch.allclose(gc[:, :S], p.obs_normalizer.normalize(prev))
    assert torch.allclose(gc[:, S:2 * S], p.obs_normalizer.normalize(obs))


@pytest.mark.parametrize("method_id", BASELINES)
def test_samplers_swappable_and_seeded(trained, method_id):
    p = trained[method_id]
    obs, goal = inputs(2)
    plans = {}
    for sampler, steps in (("ddpm", None), ("ddim", 10), ("dpmsolver++", 5)):
        a = p.plan(obs, goal, sampler=sampler, steps=steps, generator=gen(5))
        b = p.plan(obs, goal, sampler=sampler, steps=steps, generator=gen(5))
        assert torch.equal(a.actions, b.actions)  # same seed -> identical plans
        if a.states is not None:
            assert torch.equal(a.states, b.states) and torch.equal(a.states[:, 0], obs)
        assert torch.isfinite(a.actions).all()
        assert a.info["sampler"] == sampler and a.info["steps"] == (steps or 20)
        plans[sampler] = a.actions
    assert not torch.equal(plans["ddpm"], plans["ddim"])
    c = p.plan(obs, goal, generator=gen(6))
    assert not torch.equal(c.actions, p.plan(obs, goal, generator=gen(5)).actions)


def test_plan_horizon_config_and_argument():
    p = build("diffuser", plan_horizon=16)
    obs, goal = inputs(2)
    assert p.plan(obs, goal, generator=gen()).actions.shape == (2, 16, A)
    assert p.plan(obs, goal, generator=gen(), horizon=8).states.shape == (2, 8, S)
    with pytest.raises(ValueError, match="multiple"):
        p.plan(obs, goal, horizon=9)  # the U-Net with dim_mults (1, 2) takes even horizons only
    dp = build("diffusion_policy", plan_horizon=16)
    plan = dp.plan(obs, goal, generator=gen())
    assert plan.actions.shape == (2, 16, A) and plan.info["n_action_steps"] == 4


def test_plan_accepts_numpy_and_unbatched_inputs(trained):
    p = trained["diffuser"]
    plan = p.plan(np.array([0.1, 0.0], np.float32), np.array([0.5], np.float32), generator=gen())
    assert plan.actions.shape == (1, 8, A) and plan.states.shape == (1, 8, S)


@pytest.mark.parametrize("method_id", ["diffuser", "decision_diffuser", "diffusion_policy"])
def test_checkpoint_round_trip_bit_identical(method_id, tmp_path):
    p = build(method_id)
    fit(p, tmp_path, steps=12)
    q = build(method_id, seed=123)  # a differently initialised planner
    step = q.load_trained(tmp_path / method_id, meta_for(q))
    assert step == 12
    obs, goal = inputs()
    a, b = p.plan(obs, goal, generator=gen(7)), q.plan(obs, goal, generator=gen(7))
    assert torch.equal(a.actions, b.actions)
    if a.states is not None:
        assert torch.equal(a.states, b.states)
    # normalisers travel in the checkpoint
    for name, buf in p.state_dict().items():
        if "normalizer" in name:
            assert torch.equal(buf, q.state_dict()[name]), name


def test_configs_are_frozen_dataclasses():
    for mid in BASELINES:
        cfg = method_config(mid)
        assert dataclasses.is_dataclass(cfg)
        with pytest.raises(dataclasses.FrozenInstanceError):
            cfg.dim = 4  # type: ignore[misc]
