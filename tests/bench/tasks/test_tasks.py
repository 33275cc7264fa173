"""Tests of the task registry (bench/tasks): every task builds and scores, splits, rules can be met, layouts."""
from __future__ import annotations

import math

import numpy as np
import pytest
from minari import EpisodeData

from bench.tasks import TASK_IDS, UnknownTaskError, get_task, list_tasks
from bench.tasks import block as block_mod
from bench.tasks import door as door_mod
from bench.tasks import hammer as hammer_mod
from bench.tasks import pen as pen_mod
from bench.tasks.base import StateLayout, goal_rng
from bench.tasks.rules import CountSteps, HoldAtEnd, InfoFlag
from bench.tasks.wrapper import make_base_env

PAPER_IDS = {
    "door_open30", "door_open50", "door_open70", "door_open90", "door_open110", "door_close",
    "pen_full", "pen_half", "hammer_full", "hammer_half", "relocate_full", "relocate_half",
    "block_full", "block_half",
}


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return np.array_equal(np.asarray(a), np.asarray(b))


def _episode(observations, actions_len, infos=None) -> EpisodeData:
    T = actions_len
    return EpisodeData(id=0, observations=observations, actions=np.zeros((T, 1)), rewards=np.zeros(T),
                       terminations=np.zeros(T, bool), truncations=np.zeros(T, bool), infos=infos or {})


# ---------------------------------------------------------------------------------------------------------------
# Registry
# ---------------------------------------------------------------------------------------------------------------
def test_registry_has_the_papers_14_tasks():
    assert set(TASK_IDS) == PAPER_IDS
    assert [t.id for t in list_tasks()] == list(TASK_IDS)
    for tid in TASK_IDS:
        t = get_task(tid)
        assert t.id == tid and t.description and t.env_id
        assert t.max_episode_steps == {"pen": 100, "block": 100}.get(t.train_data, 200)
        assert t.describe().startswith(tid)


def test_door_angle_ids_parse():
    t = get_task("door_open@45")
    assert t.id == "door_open@45"
    assert math.isclose(t.sample_goal(goal_rng(0))["angle"], math.radians(45))
    assert t.model_edits == ()
    assert get_task("door_open@120").model_edits  # above 90 deg widens the hinge
    assert get_task("door_open@90").id == "door_open90"  # the paper's angles map to canonical ids
    assert get_task("door_open@12.5").goal_space.angle == pytest.approx(math.radians(12.5))


def test_unknown_ids_list_valid_ones():
    with pytest.raises(ValueError) as e:
        get_task("door_open_45")
    assert isinstance(e.value, UnknownTaskError)
    for tid in TASK_IDS:
        assert tid in str(e.value)
    with pytest.raises(UnknownTaskError):
        get_task("door_open@170")  # beyond the widened hinge
    with pytest.raises(ValueError):
        get_task("pen_full").get_rule("nope")


def test_cli_lists_and_shows(capsys):
    from bench.tasks.__main__ import main

    assert main([]) == 0
    out = capsys.readouterr().out
    assert all(tid in out for tid in TASK_IDS)
    assert main(["--show", "door_close"]) == 0
    out = capsys.readouterr().out
    for word in ("AdroitHandDoor-v1", "close_tol=0.35", "hold_steps=10", "start_angle=1", "hinge", "latched"):
        assert word in out
    assert main(["--show", "bogus"]) == 2


# ---------------------------------------------------------------------------------------------------------------
# Every task: build, seeded reset, step, score
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task_id", sorted(PAPER_IDS))
def test_task_env_reset_step_and_score(task_id):
    task = get_task(task_id)
    env = task.make_env()
    o1, i1 = env.reset(seed=7)
    o2, i2 = env.reset(seed=7)
    assert _same(o1, o2) and _same(i1["goal"], i2["goal"])
    o3, i3 = env.reset(seed=8)
    assert not _same(o1, o3)
    if task.goal_space.__class__.__name__ not in ("DoorGoalSpace", "HammerGoalSpace"):
        assert not _same(i1["goal"], i3["goal"])  # random goals differ between seeds
    assert task.goal_vector(i3["goal"]).ndim == 1
    env.action_space.seed(0)
    info = {}
    for t in range(task.max_episode_steps):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert isinstance(info["goal_met"], bool)
        if t < task.max_episode_steps - 1:
            assert not trunc and "task_success" not in info
    assert trunc and isinstance(info["task_success"], bool)
    assert info["task_success"] == env.episode_success()
    env.close()


def test_seed_goal_false_keeps_drawing_fresh_goals():
    env = get_task("relocate_full").make_env(seed_goal=False)
    _, a = env.reset(seed=1)
    _, b = env.reset(seed=1)
    assert not _same(a["goal"], b["goal"])
    _, c = env.reset(seed=2, options={"goal": a["goal"]})
    assert _same(c["goal"], a["goal"])
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Obs-based predicates equal the env's own flags
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task_id", ["door_open90", "pen_full", "hammer_full", "relocate_full"])
def test_d4rl_predicates_match_env_success_flag(task_id):
    task = get_task(task_id)
    rule = task.rule if task_id != "door_open90" else task.get_rule("d4rl")
    pred = rule.predicate
    env = task.make_env()
    u = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    agree = []
    for k in range(60):
        if k % 3 == 0:  # perturb the object state so that both outcomes occur
            obs, info = env.reset(seed=k)
            st = u.get_env_state()
            st = {key: np.asarray(st[key], dtype=np.float64).copy() for key in
                  {"door_open90": ("qpos", "qvel", "door_body_pos"), "pen_full": ("qpos", "qvel", "desired_orien"),
                   "hammer_full": ("qpos", "qvel", "board_pos"),
                   "relocate_full": ("qpos", "qvel", "obj_pos", "target_pos")}[task_id]}
            if task_id == "door_open90":
                st["qpos"][28] = rng.uniform(1.2, 1.5)
                st["qpos"][29] = 1.5
            elif task_id == "hammer_full":
                st["qpos"][26] = rng.uniform(0.07, 0.09)
            elif task_id == "pen_full":
                st["desired_orien"] = np.array([0.7071, 0.0, 0.7071, 0.0]) if k % 2 else st["desired_orien"]
            elif task_id == "relocate_full":
                st["target_pos"] = u.data.xpos[u.obj_body_id].copy() + rng.uniform(-0.12, 0.12, 3)
            u.set_env_state(st)
        obs, _, _, _, info = env.step(np.zeros(env.action_space.shape))
        agree.append((bool(pred(obs, env.goal)), bool(info["success"])))
    agree = np.array(agree)
    assert (agree[:, 0] == agree[:, 1]).all()
    assert agree[:, 1].any() and not agree[:, 1].all()
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Half splits
# ---------------------------------------------------------------------------------------------------------------
def test_pen_split_goals_and_filter():
    task = get_task("pen_half")
    full = get_task("pen_full")
    rng = goal_rng(0)
    test_goals = [task.sample_goal(rng) for _ in range(200)]
    assert all(g["axis"][0] < 0 for g in test_goals)
    train_like = [full.sample_goal(goal_rng(s)) for s in range(200)]
    n_right = 0
    for g in train_like:
        obs = np.zeros((6, 45))
        obs[:, 36:39] = g["axis"]
        ep = _episode(obs, 5, {"state": {"desired_orien": np.tile(g["quat"], (6, 1))}})
        keep = task.episode_filter(ep)
        assert keep == (g["axis"][0] > 0)
        assert full.episode_filter(ep)
        n_right += keep
        ep_obs_only = _episode(obs, 5)  # the target axis is also in the observation
        assert task.episode_filter(ep_obs_only) == keep
    assert 60 < n_right < 140
    # the target axis the env shows is the one the goal declares; x == sin(pitch)
    env = task.make_env()
    obs, info = env.reset(seed=3)
    np.testing.assert_allclose(obs[36:39], info["goal"]["axis"], atol=1e-9)
    assert info["goal"]["axis"][0] == pytest.approx(math.sin(info["goal"]["euler"][1]))
    np.testing.assert_allclose(obs[33:36], [1, 0, 0], atol=1e-3)  # the pen starts pointing to +x ("right")
    env.close()


def test_relocate_split_goals_filter_and_missing_target():
    task = get_task("relocate_half")
    rng = goal_rng(1)
    test_goals = np.array([task.sample_goal(rng)["target_pos"] for _ in range(200)])
    assert (test_goals[:, 0] < 0).all()
    assert (test_goals[:, 0] > -0.2).all() and (test_goals[:, 2] >= 0.15).all() and (test_goals[:, 2] <= 0.35).all()
    for s in range(50):
        tp = get_task("relocate_full").sample_goal(goal_rng(100 + s))["target_pos"]
        ep = _episode(np.zeros((4, 39)), 3, {"state": {"target_pos": np.tile(tp, (4, 1))}})
        assert task.episode_filter(ep) == (tp[0] > 0)
    with pytest.raises(KeyError, match="target"):
        task.episode_filter(_episode(np.zeros((4, 39)), 3))
    env = task.make_env()
    obs, info = env.reset(seed=0)
    u = env.unwrapped
    np.testing.assert_allclose(u.data.site_xpos[u.target_obj_site_id], info["goal"]["target_pos"], atol=1e-12)
    env.close()


def test_block_split_goals_and_filter():
    task = get_task("block_half")
    rng = goal_rng(2)
    yaws = np.array([task.sample_goal(rng)["yaw"] for _ in range(200)])
    assert (yaws < 0).all() and yaws.min() < -2.5
    for s in range(50):
        g = get_task("block_full").sample_goal(goal_rng(s))
        dg = np.zeros((3, 7))
        dg[:, 3:7] = g["quat"]
        obs = {"observation": np.zeros((3, 61)), "achieved_goal": np.zeros((3, 7)), "desired_goal": dg}
        ep = _episode(obs, 2)
        assert task.goal_from_episode(ep)["yaw"] == pytest.approx(g["yaw"])
        assert task.episode_filter(ep) == (g["yaw"] > 0)
    env = task.make_env()
    obs, info = env.reset(seed=5)
    np.testing.assert_allclose(obs["desired_goal"][3:7], info["goal"]["quat"])
    assert info["goal"]["yaw"] < 0
    env.close()


def test_full_tasks_keep_every_episode_and_door_hammer_goals_are_fixed():
    for tid in ("door_open30", "door_close", "hammer_half", "hammer_full"):
        t = get_task(tid)
        assert t.split is None and t.episode_filter(None)
        assert _same(t.sample_goal(goal_rng(0)), t.sample_goal(goal_rng(1)))
    assert get_task("hammer_half").train_data == "hammer"  # trained on the full-drive data
    assert {get_task(t).train_data for t in TASK_IDS if t.startswith("door")} == {"door"}
    assert get_task("block_full").dataset_id == "dexbench/block-rotate-z/tqc-expert-v0"


# ---------------------------------------------------------------------------------------------------------------
# Door: widened hinge, scripted success, close jam
# ---------------------------------------------------------------------------------------------------------------
def _drive_door(env, target, latch=1.5, kp=60.0, kd=6.0, steps=None, seed=0, const_force=None):
    """Roll a door task env with a PD hinge torque (qfrc_applied) and the latch held.

    The hand holds its reset pose (a zero action would put its fingers in the door's way)."""
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    hold = np.clip((u.data.qpos[:28] - u.act_mean) / u.act_rng, -1, 1)
    steps = steps or env.task.max_episode_steps
    for _ in range(steps):
        if latch is not None:
            u.data.qpos[door_mod.QPOS_LATCH] = latch
            u.data.qvel[door_mod.QPOS_LATCH] = 0.0
        q, qd = u.data.qpos[door_mod.QPOS_HINGE], u.data.qvel[door_mod.QPOS_HINGE]
        u.data.qfrc_applied[door_mod.QPOS_HINGE] = (
            const_force if const_force is not None else np.clip(kp * (target - q) - kd * qd, -30, 30))
        obs, _, _, trunc, info = env.step(hold)
    return obs, info


def test_widened_door_passes_the_standard_limit():
    wide = get_task("door_open110").make_env()
    std = get_task("door_open90").make_env()
    ow, _ = _drive_door(wide, None, const_force=15.0, steps=150)
    os_, _ = _drive_door(std, None, const_force=15.0, steps=150)
    assert ow[28] > 2.5  # swings up to the widened limit (2.6 rad, 149 deg)
    assert 1.5 < os_[28] < 1.58
    wide.close(), std.close()


@pytest.mark.parametrize("angle", [30, 50, 70, 90, 110, 45])
def test_door_open_rule_met_by_driving_the_hinge(angle):
    task = get_task(f"door_open{angle}" if angle != 45 else "door_open@45")
    env = task.make_env()
    obs, info = _drive_door(env, math.radians(angle))
    assert abs(obs[28] - math.radians(angle)) < 0.05
    assert info["task_success"] is True and info["goal_met"] is True
    # the same door held 20 degrees further open fails (goal windows of the paper's angles are disjoint)
    other = min(math.radians(angle + 20), door_mod.WIDE_HINGE_LIMIT if angle > 90 else 1.57)
    if abs(other - math.radians(angle)) > math.radians(12):
        _, info = _drive_door(env, other)
        assert info["task_success"] is False
    env.close()


def test_door_open90_d4rl_rule_and_env_flag_rule():
    task = get_task("door_open90")
    env = task.make_env(rule="d4rl")
    _, info = _drive_door(env, 1.5)
    assert info["task_success"] is True
    env_flag = task.make_env(rule="env_flag_d4rl")
    _, info = _drive_door(env_flag, 1.5)
    assert info["task_success"] is True
    _, info = _drive_door(env_flag, 1.2)
    assert info["task_success"] is False
    env.close(), env_flag.close()


def test_door_close_start_and_latch_jam():
    task = get_task("door_close")
    env = task.make_env()
    obs, info = env.reset(seed=0)
    assert obs[28] == pytest.approx(1.0) and obs[27] == 0.0
    # handle released: the latch bolt hits the frame
    obs, info = _drive_door(env, None, latch=None, const_force=-20.0)
    assert 0.29 < obs[28] < 0.33, obs[28]  # measured jam angle ~0.312 rad
    assert info["task_success"] is True  # "back against the frame" counts as closed
    assert task.get_rule("latched").evaluate(np.stack([obs] * 10), env.goal) is False
    # latch held turned: the door shuts
    obs, info = _drive_door(env, None, latch=1.5, const_force=-20.0)
    assert obs[28] < 0.02
    assert info["task_success"] is True
    assert task.get_rule("latched").evaluate(np.stack([obs] * 10), env.goal) is True
    # left open: fails
    obs, info = _drive_door(env, None, latch=None, const_force=0.0)
    assert info["task_success"] is False
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Pen, relocate, hammer, block: scripted states meet the rules
# ---------------------------------------------------------------------------------------------------------------
def _pen_joints_for_axis(u, axis):
    """Pen rotation joints (OBJRx, OBJRy) that point the pen along `axis` (body frame rotated by euler 0,1.57,0)."""
    from gymnasium_robotics.utils import rotations

    R = rotations.quat2mat(u.model.body_quat[u.obj_body_id])
    v = R.T @ np.asarray(axis)
    return math.atan2(-v[1], v[2]), math.asin(np.clip(v[0], -1, 1))


@pytest.mark.parametrize("task_id", ["pen_full", "pen_half"])
def test_pen_rule_met_by_setting_the_pen(task_id):
    task = get_task(task_id)
    env = task.make_env()
    u = env.unwrapped
    for seed in (0, 1):
        obs, info = env.reset(seed=seed)
        a, b = _pen_joints_for_axis(u, info["goal"]["axis"])
        for _ in range(task.max_episode_steps):
            u.data.qpos[24:30] = [0, 0, 0, a, b, 0]
            u.data.qvel[24:30] = 0
            obs, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
            assert step_info["goal_met"] == bool(step_info["success"])
        assert float(obs[33:36] @ obs[36:39]) > 0.99
        assert step_info["task_success"] is True
        # untouched pen: fails
        env.reset(seed=seed)
        for _ in range(task.max_episode_steps):
            _, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
        assert step_info["task_success"] is False
    env.close()


@pytest.mark.parametrize("task_id", ["relocate_full", "relocate_half"])
def test_relocate_rule_met_by_placing_the_ball(task_id):
    task = get_task(task_id)
    env = task.make_env()
    u = env.unwrapped
    obs, info = env.reset(seed=4)
    offset = info["goal"]["target_pos"] - u.model.body_pos[u.obj_body_id]
    for _ in range(task.max_episode_steps):
        u.data.qpos[30:33] = offset
        u.data.qvel[30:36] = 0
        obs, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
    assert np.linalg.norm(obs[36:39]) < 0.02
    assert step_info["task_success"] is True
    # recorded the same way, the dataset scorer agrees (target from infos['state'])
    traj, _ = env.trajectory()
    ep_obs = np.concatenate([traj[:1], traj])
    ep = _episode(ep_obs, len(traj), {"state": {"target_pos": np.tile(info["goal"]["target_pos"], (len(ep_obs), 1))}})
    assert task.score_episode(ep) is True
    env.reset(seed=4)
    for _ in range(task.max_episode_steps):
        _, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
    assert step_info["task_success"] is False
    env.close()


def _hammer_rollout(env, insertion, lift_hammer=False, hammer_to_nail=False):
    u = env.unwrapped
    obs, info = env.reset(seed=0)
    st = u.get_env_state()
    st = {k: np.asarray(st[k], dtype=np.float64).copy() for k in ("qpos", "qvel", "board_pos")}
    st["qpos"][26] = insertion
    u.set_env_state(st)
    hammer_q = 27  # hammer free joints OBJTx.. start at qpos[27]
    for _ in range(env.task.max_episode_steps):
        if hammer_to_nail:  # park the hammer head on the nail head
            head = hammer_mod.hammer_head_position(u._get_obs())
            u.data.qpos[hammer_q:hammer_q + 3] += u.data.site_xpos[u.target_obj_site_id] - head
            u.data.qvel[hammer_q:hammer_q + 6] = 0
        obs, _, _, _, info = env.step(np.zeros(env.action_space.shape))
    return obs, info


def test_hammer_rules_met_by_setting_the_nail():
    half = get_task("hammer_half").make_env()
    obs, info = _hammer_rollout(half, 0.04)
    assert abs(obs[26] - 0.04) < 0.002  # the nail's friction keeps it where it was set
    assert info["task_success"] is True
    _, info = _hammer_rollout(half, 0.065)  # overshoot
    assert info["task_success"] is False
    _, info = _hammer_rollout(half, 0.0)  # not driven
    assert info["task_success"] is False
    _, info = _hammer_rollout(half, 0.04, hammer_to_nail=True)  # hammer left on the nail
    assert info["task_success"] is False
    assert hammer_mod.half_drive_rule(retract_dist=0.0).evaluate(
        np.stack([obs] * 3), {"target_depth": 0.04})  # retract check disabled
    full = get_task("hammer_full").make_env()
    _, info = _hammer_rollout(full, 0.085)
    assert info["task_success"] is True and info["success"]
    _, info = _hammer_rollout(full, 0.04)
    assert info["task_success"] is False
    half.close(), full.close()


@pytest.mark.parametrize("task_id", ["block_full", "block_half"])
def test_block_rule_met_by_setting_the_block(task_id):
    task = get_task(task_id)
    env = task.make_env()
    u = env.unwrapped
    obs, info = env.reset(seed=11)
    for _ in range(task.max_episode_steps):
        q = u._utils.get_joint_qpos(u.model, u.data, "object:joint").copy()
        q[3:7] = info["goal"]["quat"]
        u._utils.set_joint_qpos(u.model, u.data, "object:joint", q)
        u._utils.set_joint_qvel(u.model, u.data, "object:joint", np.zeros(6))
        obs, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
        assert step_info["goal_met"] == bool(step_info["is_success"])
    assert step_info["is_success"] and step_info["task_success"] is True
    assert task.get_rule("any_last5").evaluate(*env.trajectory()[:1], info["goal"])
    env.reset(seed=11)
    for _ in range(task.max_episode_steps):
        _, _, _, _, step_info = env.step(np.zeros(env.action_space.shape))
    assert step_info["task_success"] == bool(step_info["is_success"])
    env.close()


# ---------------------------------------------------------------------------------------------------------------
# Rules on arrays
# ---------------------------------------------------------------------------------------------------------------
def test_rule_aggregators_on_arrays():
    obs = np.zeros((200, 39))
    goal = {"angle": 1.0}
    hold = HoldAtEnd(door_mod.HingeNear(angle_tol=0.1), hold_steps=10)
    obs[-10:, 28] = 1.05
    assert hold.evaluate(obs, goal)
    obs[-10, 28] = 0.8
    assert not hold.evaluate(obs, goal)
    assert not hold.evaluate(obs[-5:], goal)  # shorter than the window
    count = CountSteps(InfoFlag("success"), min_steps=25)
    flags = np.zeros(200, bool)
    flags[:25] = True
    assert not count.evaluate(obs, goal, {"success": flags})
    flags[25] = True
    assert count.evaluate(obs, goal, {"success": flags})
    with pytest.raises(KeyError):
        count.evaluate(obs, goal, {})


# ---------------------------------------------------------------------------------------------------------------
# Layouts
# ---------------------------------------------------------------------------------------------------------------
def test_layout_slices_in_range_and_validation():
    for t in list_tasks():
        lay = t.layout
        for name in lay.names:
            sl = lay.slice(name)
            assert 0 <= sl.start < sl.stop <= lay.obs_dim
        for role in ("contact", "object", "goal_quantity"):
            assert lay.role(role)
    with pytest.raises(ValueError):
        StateLayout(obs_dim=10, fields=(("a", 5, 11),))
    with pytest.raises(ValueError):
        StateLayout(obs_dim=10, fields=(("a", 0, 2), ("a", 2, 3)))
    with pytest.raises(ValueError):
        StateLayout(obs_dim=10, fields=(("a", 0, 2),), roles=(("contact", ("b",)),))
    lay = door_mod.LAYOUT
    with pytest.raises(ValueError):
        lay.get(np.zeros((2, 40)), "hinge")
    torch = pytest.importorskip("torch")
    x = torch.arange(2 * 3 * 39, dtype=torch.float32).reshape(2, 3, 39)
    assert lay.get(x, "hinge").shape == (2, 3, 1)
    assert torch.equal(lay.get(x, "palm"), x[..., 29:32])
    assert lay.select(x, ["latch", "hinge"]).shape == (2, 3, 2)


def test_layouts_match_the_simulator():
    # door
    env = make_base_env(get_task("door_open90"))
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(env.action_space.sample())
    L = door_mod.LAYOUT
    np.testing.assert_allclose(L.get(obs, "palm"), u.data.site_xpos[u.grasp_site_id])
    np.testing.assert_allclose(L.get(obs, "handle"), u.data.site_xpos[u.handle_site_id])
    jn = u._model_names.joint_name2id
    assert L.get(obs, "hinge")[0] == u.data.qpos[u.model.jnt_qposadr[jn["door_hinge"]]]
    assert L.get(obs, "latch")[0] == u.data.qpos[u.model.jnt_qposadr[jn["latch"]]]
    np.testing.assert_allclose(L.get(obs, "hand_joints"), u.data.qpos[1:28])
    env.close()
    # hammer
    env = make_base_env(get_task("hammer_full"))
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(env.action_space.sample())
    L = hammer_mod.LAYOUT
    jn = u._model_names.joint_name2id
    assert L.get(obs, "nail_insertion")[0] == u.data.qpos[u.model.jnt_qposadr[jn["nail_dir"]]]
    np.testing.assert_allclose(L.get(obs, "nail_head"), u.data.site_xpos[u.target_obj_site_id])
    np.testing.assert_allclose(L.get(obs, "hammer_pos"), u.data.xpos[u.obj_body_id])
    np.testing.assert_allclose(hammer_mod.hammer_head_position(obs), u.data.site_xpos[u.tool_site_id], atol=1e-9)
    env.close()
    # pen
    env = make_base_env(get_task("pen_full"))
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(pen_mod.LAYOUT.get(obs, "pen_pos"), u.data.xpos[u.obj_body_id])
    np.testing.assert_allclose(pen_mod.target_axis(u.model.body_quat[u.target_obj_body_id]),
                               pen_mod.LAYOUT.get(obs, "target_axis"), atol=1e-9)
    env.close()
    # relocate
    env = make_base_env(get_task("relocate_full"))
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    from bench.tasks import relocate as relocate_mod

    L = relocate_mod.LAYOUT
    palm, ball = u.data.site_xpos[u.S_grasp_site_id], u.data.xpos[u.obj_body_id]
    np.testing.assert_allclose(L.get(obs, "palm_minus_ball"), palm - ball)
    np.testing.assert_allclose(L.get(obs, "ball_minus_target"), ball - u.data.site_xpos[u.target_obj_site_id])
    env.close()
    # block
    env = make_base_env(get_task("block_full"))
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    L = block_mod.LAYOUT
    np.testing.assert_allclose(L.get(obs, "object_pos"), obs["achieved_goal"][:3])
    np.testing.assert_allclose(L.get(obs, "object_quat"), obs["achieved_goal"][3:])
    np.testing.assert_allclose(L.get(obs, "object_qvel"), u._utils.get_joint_qvel(u.model, u.data, "object:joint"))
    assert len([n for n in u._model_names.joint_names if n.startswith("robot0:")]) == 24
    env.close()


def test_door_angle_encodings_match_the_simulator():
    """The handle position, palm - handle and the open flag that `angle_encodings` derives from the hinge and latch
    angles (and the door frame of another observation of the episode) are what the simulator observes."""
    import mujoco
    import torch

    env = get_task("door_open110").make_env()  # widened: hinge angles past 90 degrees too
    u = env.unwrapped
    for seed in range(3):
        ref, _ = env.reset(seed=seed)
        for hinge, latch in ((0.3, 0.2), (1.2, 1.0), (1.5, 0.0), (2.2, 1.5)):
            u.data.qpos[door_mod.QPOS_HINGE], u.data.qpos[door_mod.QPOS_LATCH] = hinge, latch
            mujoco.mj_forward(u.model, u.data)
            obs = u._get_obs()
            guess = ref.copy()
            guess[door_mod.OBS_HINGE], guess[door_mod.OBS_LATCH], guess[29:32] = hinge, latch, obs[29:32]
            enc = door_mod.angle_encodings(torch.tensor(guess[None]), torch.tensor(ref[None]))[0].numpy()
            np.testing.assert_allclose(enc, obs, atol=1e-9)
    env.close()
