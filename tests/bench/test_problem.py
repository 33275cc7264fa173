"""bench.problem: planning problems for every task; goal functions; presets and horizons."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.evaluation import episode_seed, horizons_for
from bench.presets import PRESETS, UnknownPresetError, get_preset
from bench.problem import env_family, planning_problem
from bench.tasks import TASK_IDS, get_task, list_families

ALL_TASKS = (*TASK_IDS, "door_open@45")


def _goals(task, n=3):
    return torch.tensor(np.stack([task.goal_vector(task.sample_goal_for_seed(s)) for s in range(n)]))


@pytest.mark.parametrize(("task_id", "resolved"), [
    ("door_open30", "decision_diffuser"), ("door_open@45", "decision_diffuser"), ("hammer_full", "decision_diffuser"),
    ("relocate_half", "decision_diffuser"), ("pen_full", "diffusion_policy"), ("block_half", "diffusion_policy")])
def test_cond_dp_is_the_familys_choice(task_id, resolved):
    """The paper's "Conditional DP" column: Decision Diffuser on door / hammer / relocate, Diffusion Policy on pen /
    block, chosen by the task's family and passed to the registry on the problem."""
    from methods.registry import get_method

    assert get_method("cond_dp").resolve(planning_problem(task_id)).id == resolved


@pytest.mark.parametrize("task_id", ALL_TASKS)
def test_problem_builds_from_the_task_layout(task_id):
    task = get_task(task_id)
    p = planning_problem(task)
    assert p.task_id == task.id and p.obs_dim == task.layout.obs_dim
    assert p.goal_dim == len(task.goal_vector(task.sample_goal_for_seed(0)))
    for name, start, stop in task.layout.fields:  # the task's real layout is kept as is
        assert p.fields[name] == (start, stop)
    for role in ("hand", "contact", "object", "goal_quantity", "fingers"):
        assert p.role_dims(role), f"{task_id}: role {role} is empty"
        assert all(0 <= d < p.obs_dim for d in p.role_dims(role))
    assert p.in_hand == (env_family(task) in ("pen", "block"))
    if not p.in_hand:
        assert "palm" in p.roles
    assert p.guidance_scale in (500.0, 1000.0, 2000.0)
    assert p.guidance_scale == task.family.guidance_scale
    assert p.action_dim == task.family.action_dim and p.extras["cond_dp"] == task.family.cond_dp
    assert p.max_episode_steps == task.max_episode_steps
    assert planning_problem(task, max_episode_steps=24).max_episode_steps == 24
    assert planning_problem(task_id).obs_dim == p.obs_dim  # ids work too


@pytest.mark.parametrize("task_id", ALL_TASKS)
def test_goal_functions(task_id):
    task = get_task(task_id)
    p = planning_problem(task)
    goal = _goals(task)
    B, H = goal.shape[0], 5
    torch.manual_seed(0)
    base = 0.1 * torch.randn(B, H, p.obs_dim, dtype=torch.float64)
    dims, values = p.goal_inpaint(goal)
    dims = list(dims)
    assert len(dims) == values.shape[1] and values.shape[0] == B
    assert all(0 <= d < p.obs_dim for d in dims) and len(set(dims)) == len(dims)
    assert set(dims) <= set(p.role_dims("goal_quantity")) | set(p.role_dims("object")) | set(p.dims(*p.fields))

    at = base.clone()
    at[:, :, dims] = values[:, None, :]
    off = at.clone()
    off[:, :, dims] = values[:, None, :] + 0.3 * torch.tensor([1.0, -1.0, 0.5, -0.5][: len(dims)] * 3,
                                                              dtype=torch.float64)[: len(dims)]
    at.requires_grad_(True)
    e_at = p.goal_energy(at, goal)
    assert e_at.shape == (B,)
    e_at.sum().backward()
    assert at.grad is not None and torch.isfinite(at.grad).all()
    with torch.no_grad():
        e_off = p.goal_energy(off, goal)
    assert (e_at.detach() > e_off).all(), f"{task_id}: energy at the goal {e_at} not above off it {e_off}"

    # the energy is differentiable away from the goal too (off the |.| kink)
    off.requires_grad_(True)
    p.goal_energy(off, goal).sum().backward()
    assert off.grad[:, :, p.role_dims("goal_quantity")].abs().sum() > 0

    cond = p.goal_condition(at[:, 0].detach(), goal)
    assert cond.shape == (B, p.cond_dim)
    assert torch.allclose(cond, torch.zeros_like(cond), atol=1e-9), "goal difference is 0 at the goal"
    assert p.goal_condition(off[:, 0].detach(), goal).abs().sum() > 0

    cd = p.extras["contact_distance"](base)
    assert cd.shape == (B, H) and (cd >= 0).all()


def test_energies_in_physical_units():
    door = planning_problem("door_open30")
    s = torch.zeros(1, 4, 39)
    s[..., 28] = 1.0
    g = torch.tensor([[0.5]])
    assert torch.allclose(door.goal_energy(s, g), torch.tensor([-0.5]))
    assert torch.allclose(door.goal_condition(s[:, 0], g), torch.tensor([[-0.5]]))
    close = planning_problem("door_close")
    gc = torch.tensor([[0.0]])
    assert torch.allclose(close.goal_energy(s, gc), torch.tensor([-1.0]))
    hammer = planning_problem("hammer_full")
    s = torch.zeros(1, 2, 46)
    s[..., 26] = 0.0316
    assert torch.allclose(hammer.goal_energy(s, torch.tensor([[0.0816]])), torch.tensor([-0.05]))
    reloc = planning_problem("relocate_full")
    s = torch.zeros(1, 2, 39)
    s[..., 36:39] = torch.tensor([0.3, 0.4, 0.0])  # ball - target
    s[..., 30:33] = torch.tensor([0.0, 0.06, 0.08])  # palm - ball
    assert torch.allclose(reloc.goal_energy(s, torch.zeros(1, 3)), torch.tensor([-0.5]))
    assert torch.allclose(reloc.extras["contact_distance"](s), torch.full((1, 2), 0.1))
    pen = planning_problem("pen_full")
    s = torch.zeros(1, 2, 45)
    s[..., 33:36] = torch.tensor([1.0, 0.0, 0.0])
    assert torch.allclose(pen.goal_energy(s, torch.tensor([[0.0, 0.0, 1.0]])), torch.tensor([0.0]), atol=1e-6)
    assert torch.allclose(pen.goal_energy(s, torch.tensor([[1.0, 0.0, 0.0]])), torch.tensor([1.0]), atol=1e-6)
    block = planning_problem("block_full")
    s = torch.zeros(1, 2, 61)
    s[..., 57:61] = torch.tensor([-1.0, 0.0, 0.0, 0.0])  # -q is the same rotation as q
    assert torch.allclose(block.goal_energy(s, torch.tensor([[1.0, 0.0, 0.0, 0.0]])), torch.tensor([0.0]),
                          atol=1e-6)
    assert torch.allclose(block.goal_condition(s[:, 0], torch.tensor([[1.0, 0.0, 0.0, 0.0]])),
                          torch.zeros(1, 4), atol=1e-6)


def test_roles_name_the_right_quantities():
    door = planning_problem("door_open90")
    assert door.role_dims("palm") == [29, 30, 31] and door.role_dims("contact") == [32, 33, 34]
    assert door.role_dims("goal_quantity") == [28]
    hammer = planning_problem("hammer_full")
    assert hammer.role_dims("palm") == [33, 34, 35] and hammer.role_dims("contact") == [36, 37, 38]
    reloc = planning_problem("relocate_half")
    assert reloc.role_dims("contact") == [30, 31, 32] and reloc.role_dims("palm") == []
    pen = planning_problem("pen_half")
    assert pen.role_dims("fingers") == list(range(2, 24)) and pen.in_hand
    assert pen.role_dims("object")[:6] == [24, 25, 26, 33, 34, 35]
    block = planning_problem("block_half")
    assert block.obs_dim == 61 and block.goal_dim == 4 and block.role_dims("goal_quantity") == [57, 58, 59, 60]


def test_presets_and_horizons():
    assert set(PRESETS) == {"smoke", "quick", "cpu", "paper", "lean"}
    paper = get_preset("paper")
    assert paper.train.steps == 500_000 and paper.train.batch_size == 256 and paper.train.lr == 2e-4
    assert paper.planner == {"dim": 32, "dim_mults": (1, 2, 4, 8), "horizon": 32, "n_diffusion_steps": 20}
    assert (paper.protocol.tries, paper.protocol.seeds) == (3, 10)
    smoke = get_preset("smoke")
    assert smoke.planner["dim"] == 8 and smoke.planner["horizon"] == 8 and smoke.protocol.max_episode_steps
    # the checkpoint identity ignores resumable fields (raising steps continues a run)
    assert "steps" not in smoke.key()["train"] and smoke.key()["name"] == "smoke"
    lean = get_preset("lean")  # trained to the gates: its curve's checkpoints are kept, and stay out of the key
    assert lean.train.keep_steps and all(s % lean.train.checkpoint_every == 0 for s in lean.train.keep_steps)
    assert "keep_steps" not in lean.key()["train"] and lean.planner["horizon"] == 16
    with pytest.raises(UnknownPresetError, match="valid presets: smoke, quick, cpu, paper, lean"):
        get_preset("huge")

    assert horizons_for(get_task("door_open30")) == get_task("door_open30").family.horizons
    # every task plans at the training horizon and executes 8 (docs/protocol.md section 4: the measured choice)
    assert all((f.horizons.plan_horizon, f.horizons.replan_every) == (32, 8) for f in list_families())
    assert horizons_for(get_task("pen_full")).plan_horizon == 32
    assert horizons_for(get_task("pen_full"), train_horizon=8).plan_horizon == 8  # capped at training horizon
    h = horizons_for(get_task("hammer_full"), plan_horizon=16, replan_every=32)
    assert h.plan_horizon == 16 and h.replan_every == 16
    assert episode_seed(0, 0) != episode_seed(1, 0) != episode_seed(0, 1)
    assert episode_seed(2, 3) == episode_seed(2, 3) and episode_seed(0, 0, "tune") != episode_seed(0, 0)


@pytest.mark.parametrize("task_id", ["door_open30", "hammer_full", "relocate_full", "pen_full", "block_full"])
def test_contact_distance_has_finite_gradient_at_contact(task_id):
    p = planning_problem(task_id)
    s = torch.zeros(2, 3, p.obs_dim, requires_grad=True)
    d = p.extras["contact_distance"](s)
    if p.in_hand:  # held from the start: distance 0, always the object phase
        assert (d == 0).all()
    else:
        d.sum().backward()
        assert torch.isfinite(s.grad).all()
    assert p.extras["contact_distance"](torch.zeros(2, p.obs_dim)).shape == (2,)  # (B, S) current states too
