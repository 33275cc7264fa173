"""data_collection.block: TQC+HER training with exact resume, actor export, and the successful-episode collector."""
from __future__ import annotations

import json
import tempfile

import numpy as np
import pytest

pytest.importorskip("sb3_contrib")
pytest.importorskip("safetensors")

from bench.tasks.block import BLOCK_FULL, BLOCK_HALF, DATASET_ID, quat_yaw  # noqa: E402
from data_collection import minari_io  # noqa: E402
from data_collection.block import collect as bcollect  # noqa: E402
from data_collection.block import env as benv  # noqa: E402
from data_collection.block.config import CONFIGS, get_config  # noqa: E402
from data_collection.block.expert import BlockExpert, export_actor  # noqa: E402
from data_collection.block.train import train  # noqa: E402

KW = dict(eval_every=300, eval_episodes=2, checkpoint_every=300, log_every=300, progress=False)


def _weights(model):
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def test_configs_name_their_sources():
    fast, zoo, norm, g99 = CONFIGS["fast"], CONFIGS["zoo"], CONFIGS["fast_norm"], CONFIGS["fast_g0.99"]
    assert norm == fast.with_changes(name="fast_norm", normalize_obs=True), "fast_norm changes one factor"
    assert g99 == fast.with_changes(name="fast_g0.99", gamma=0.99), "fast_g0.99 changes one factor"
    assert (fast.batch_size, fast.net_arch, fast.n_envs, fast.learning_rate, fast.gamma, fast.tau,
            fast.n_sampled_goal, fast.goal_selection_strategy) == (256, (256,) * 3, 2, 1e-3, 0.95, 0.05, 4, "future")
    assert (zoo.batch_size, zoo.net_arch) == (2048, (512,) * 3)
    for cfg in (fast, zoo, norm, g99):
        assert cfg.learning_starts > 100 * cfg.n_envs
        assert set(cfg.hyperparameters()) - {"name"} <= set(cfg.sources), "every hyperparameter has a source"
    with pytest.raises(KeyError):
        get_config("nope")


@pytest.mark.parametrize("n_envs,learning_starts,norm", [(1, 150, False), (2, 250, False), (2, 250, True)],
                         ids=["1env-episode-boundary", "2envs-mid-episode", "2envs-obs-normalised"])
def test_resume_is_bit_exact(tmp_path, n_envs, learning_starts, norm, monkeypatch):
    """300 steps, checkpoint, resume to 600 == 600 uninterrupted (with 2 envs 300 steps is mid-episode); training
    leaves no log folders in the temp directory."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    cfg = get_config("tiny").with_changes(n_envs=n_envs, learning_starts=learning_starts, normalize_obs=norm)
    a = train(cfg, 600, tmp_path / "a", **KW)
    b300 = train(cfg, 300, tmp_path / "b", **KW)
    w300 = _weights(b300["model"])
    assert (tmp_path / "b" / "LATEST").read_text().strip() == "ckpt_000000300"
    ck = tmp_path / "b" / "ckpt_000000300"
    assert {p.name for p in ck.iterdir()} == {"model.zip", "replay_buffer.pkl", "state.pkl", "info.json"}
    b = train(cfg, 600, tmp_path / "b", **KW)
    wa, wb = _weights(a["model"]), _weights(b["model"])
    assert wa.keys() == wb.keys()
    assert all(np.array_equal(wa[k].numpy(), wb[k].numpy()) for k in wa), "resumed run differs"
    assert any(not np.array_equal(wa[k].numpy(), w300[k].numpy()) for k in wa), "training changed nothing"
    assert a["model"].num_timesteps == b["model"].num_timesteps == 600
    assert a["model"]._n_updates == b["model"]._n_updates > 0
    for run in ("a", "b"):
        evals = [json.loads(l) for l in (tmp_path / run / "eval.jsonl").read_text().splitlines()]
        assert [e["steps"] for e in evals] == [300, 600] and all(0 <= e["success"] <= 1 for e in evals)
        curve = [json.loads(l) for l in (tmp_path / run / "curve.jsonl").read_text().splitlines()]
        assert [c["steps"] for c in curve] == [300, 600]
        assert (tmp_path / run / "best_actor.safetensors").is_file()
        assert [p.name for p in (tmp_path / run).glob("ckpt_*")] == ["ckpt_000000600"], "old checkpoints pruned"
    assert [e["success"] for e in a["evals"]] == [e["success"] for e in b["evals"]]
    assert not list((tmp_path / "tmp").glob("SB3-*")), "training left SB3 log folders in the temp directory"
    if norm:
        ra, rb = a["model"].get_vec_normalize_env().obs_rms, b["model"].get_vec_normalize_env().obs_rms
        assert all(np.array_equal(ra[k].mean, rb[k].mean) and ra[k].count == rb[k].count for k in ra)


def test_run_dir_mismatch_and_max_minutes(tmp_path):
    from data_collection.block.train import TrainError

    cfg = get_config("tiny")
    out = train(cfg, 600, tmp_path, max_minutes=0.0, **KW)
    assert out["stopped"] == "max_minutes" and out["steps"] == 300
    assert (tmp_path / "ckpt_000000300" / "state.pkl").is_file()
    with pytest.raises(TrainError, match="other settings"):
        train(cfg.with_changes(batch_size=64), 600, tmp_path, **KW)


def test_init_from_another_runs_checkpoint_changes_only_optimisation_settings(tmp_path):
    from data_collection.block.train import TrainError

    cfg = get_config("tiny")
    train(cfg, 300, tmp_path / "parent", **KW)
    ck = tmp_path / "parent" / "ckpt_000000300"
    child_cfg = cfg.with_changes(name="tiny_lr", learning_rate=3e-4)
    out = train(child_cfg, 600, tmp_path / "child", init_from=ck, **KW)
    model = out["model"]
    assert model.num_timesteps == 600 and model.learning_rate == 3e-4
    assert all(g["lr"] == 3e-4 for g in model.actor.optimizer.param_groups), "the new rate reaches Adam"
    ident = json.loads((tmp_path / "child" / "run.json").read_text())["identity"]
    assert ident["init_from"] == {"checkpoint": "parent/ckpt_000000300", "steps": 300, "parent_config": "tiny",
                                  "changed": {"learning_rate": 3e-4}}
    assert [e["steps"] for e in out["evals"]] == [600], "the child's evaluations are its own"
    import shutil

    shutil.rmtree(ck)  # the parent run moved on (only its latest checkpoint is kept)
    again = train(child_cfg, 600, tmp_path / "child", init_from=ck, **KW)  # the same command still resumes
    assert again["steps"] == 600 and again["evals"] == out["evals"]
    train(cfg, 300, tmp_path / "parent2", **KW)
    ck = tmp_path / "parent2" / "ckpt_000000300"
    with pytest.raises(TrainError, match="only learning_rate, batch_size, tau, gradient_steps may change"):
        train(cfg.with_changes(net_arch=(16, 16)), 600, tmp_path / "other", init_from=ck, **KW)
    with pytest.raises(TrainError, match="not a complete checkpoint"):
        train(child_cfg, 600, tmp_path / "other2", init_from=tmp_path / "parent", **KW)


@pytest.mark.parametrize("norm", [False, True], ids=["raw", "obs-normalised"])
def test_actor_export_matches_sb3_predict(tmp_path, norm):
    out = train(get_config("tiny").with_changes(normalize_obs=norm), 300, tmp_path / "run", target=0.0, **KW)
    model = out["model"]
    vn = model.get_vec_normalize_env()
    prep = vn.normalize_obs if norm else (lambda o: o)
    assert (tmp_path / "run" / "actor.safetensors").is_file(), "target 0 -> expert candidate exported"
    path = export_actor(model, tmp_path / "x" / "actor.safetensors", {"steps": 300})
    expert = BlockExpert(path)
    meta = json.loads((tmp_path / "x" / "actor.json").read_text())
    assert meta["architecture"]["hidden"] == [32, 32] and (meta["obs_normalisation"] is None) == (not norm)
    env = benv.make_env()
    obs, _ = env.reset(seed=3)
    rows = []
    for _ in range(20):
        rows.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    for o in rows:
        ref = model.predict(prep(o), deterministic=True)[0]
        np.testing.assert_allclose(expert.act(o), ref, rtol=0, atol=1e-6)
    batch = {k: np.stack([o[k] for o in rows]) for k in rows[0]}
    np.testing.assert_allclose(expert.act_batch(batch), model.predict(prep(batch), deterministic=True)[0], atol=1e-6)


# ----- collector -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def random_set(tmp_path_factory):
    """6 keep-all random-policy episodes, written under the tqc-expert id in a tmp root (bench reads that id)."""
    root = tmp_path_factory.mktemp("block_data")
    out = bcollect.collect(episodes=6, out=root, policy="random", keep_all=True, chunk_size=4,
                           dataset_id=DATASET_ID, progress=False, argv=["test"])
    return root, out


def test_collector_writes_loadable_replayable_dataset(random_set):
    root, out = random_set
    ds = minari_io.load_local(DATASET_ID, root)
    assert ds.total_episodes == 6 and ds.total_steps == 600
    prov = ds.storage.metadata["dexbench_provenance"]
    assert prov["source"] == "random" and "SMOKE TESTS ONLY" in prov["policy"] and prov["keep_all"] is True
    assert prov["tries"] == 6 and prov["versions"]["mujoco"] and prov["rule_vs_info_flag_mismatches"] == 0
    env = benv.make_env()
    for i in range(ds.total_episodes):
        ep = ds[i]
        assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
        assert ep.observations["observation"].shape == (101, 61) and ep.actions.shape == (100, 20)
        assert ep.infos["is_success"].shape == (100,) and ep.infos["state"]["qpos"].shape == (101, 38)
    ep = ds[1]
    st = ep.infos["state"]
    obs = benv.set_replay_state(env, {k: st[k][0] for k in benv.REPLAY_KEYS})
    np.testing.assert_allclose(obs["observation"], ep.observations["observation"][0], atol=1e-12)
    for t in range(100):
        obs, *_ , info = env.step(ep.actions[t])
        assert bool(info["is_success"]) == bool(ep.infos["is_success"][t])
    np.testing.assert_allclose(obs["observation"], ep.observations["observation"][100], atol=1e-9)
    # and mid-episode: restore the state at t=50 and step once
    obs = benv.set_replay_state(env, {k: st[k][50] for k in benv.REPLAY_KEYS})
    obs, *_ = env.step(ep.actions[50])
    np.testing.assert_allclose(obs["observation"], ep.observations["observation"][51], atol=1e-9)
    env.close()


def test_keep_successful_filter_on_known_verdicts(tmp_path, random_set):
    """Even seeds get the goal set (as bench's BlockGoalSpace.apply does) to the block's final orientation of the
    same (goal-independent, random-action) rollout, so the env itself scores them successful; odd seeds keep
    the env's random goal and fail. The collector must keep exactly the even ones, in order."""
    root, _ = random_set
    ds = minari_io.load_local(DATASET_ID, root)
    final_quat = {int(ds[i].id): ds[i].observations["achieved_goal"][-1, 3:7] for i in range(6)}
    seeds = {int(s) for s in range(6)}
    assert {int(ds[i].id) for i in range(6)} == seeds

    def final_orientation_goal(seed):
        return final_quat[seed] if seed % 2 == 0 else None

    assert bcollect.keep_successful([False, True, True, False, True], 2) == [1, 2]
    out = bcollect.collect(episodes=2, out=tmp_path, policy="random", chunk_size=2, max_tries=6, progress=False,
                           goal_hook=final_orientation_goal)
    assert out["tries"] == 4 and out["kept"] == 2, "stops once 2 are kept (after tries 0..3)"
    got = minari_io.load_local(bcollect.RANDOM_DATASET_ID, tmp_path)
    prov = got.storage.metadata["dexbench_provenance"]
    assert prov["n_successful_tries"] == 2 and prov["success_rate"] == 0.5 and prov["goal_hook"]
    for ep in got:
        assert bool(ep.infos["is_success"][-1]) and BLOCK_FULL.score_episode(ep)
    kept_goals = [got[i].observations["desired_goal"][0, 3:7] for i in range(2)]
    np.testing.assert_allclose(kept_goals, [final_quat[0], final_quat[2]])
    with pytest.raises(bcollect.CollectError, match="only 0 successful"):
        bcollect.collect(episodes=1, out=tmp_path / "none", policy="random", max_tries=2, progress=False)


def test_half_split_on_collected_data(random_set):
    from bench.data import training_episodes

    root, _ = random_set
    ds = minari_io.load_local(DATASET_ID, root)
    yaws = [quat_yaw(ds[i].observations["desired_goal"][0, 3:7]) for i in range(6)]
    pos = [y > 0 for y in yaws]
    assert 0 < sum(pos) < 6, f"seeds 0..5 should give both signs: {yaws}"
    assert [BLOCK_HALF.episode_filter(ds[i]) for i in range(6)] == pos
    full, half = training_episodes("block_full", root=root), training_episodes("block_half", root=root)
    assert len(full) == 6 and len(half) == sum(pos)
    for g in half.goals:
        assert quat_yaw(np.asarray(g, dtype=np.float64)) > 0, "block_half trains on positive goal yaw only"
    rng = np.random.default_rng(0)
    assert all(BLOCK_HALF.sample_goal(rng)["yaw"] < 0 for _ in range(20)), "and tests on negative yaw"


def test_committed_expert_collects_only_successful_episodes(tmp_path, monkeypatch):
    """The committed actor (results/block_expert/actor.safetensors, the default policy) passes its own bar on the
    collector's seeds too, and what it writes is a Minari dataset of successful episodes only, each of which
    bench's rule scores successful, with the expert's rate in the metadata."""
    import minari

    assert bcollect.DEFAULT_POLICY.is_file() and BlockExpert(bcollect.DEFAULT_POLICY).meta["eval"]["success"] >= 0.6
    out = bcollect.collect(episodes=4, out=tmp_path, chunk_size=4, progress=False, argv=["test"])
    assert out["kept"] == 4 and out["tries"] >= 4
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))  # minari's own loader, not ours
    ds = minari.load_dataset(DATASET_ID)
    assert ds.total_episodes == 4
    prov = ds.storage.metadata["dexbench_provenance"]
    assert prov["source"] != "random" and prov["keep_all"] is False and prov["rule_vs_info_flag_mismatches"] == 0
    assert prov["n_successful_tries"] >= 4 and prov["success_rate"] == prov["n_successful_tries"] / prov["tries"]
    for ep in ds:
        assert bool(ep.infos["is_success"][-1]) and BLOCK_FULL.score_episode(ep)


def test_missing_policy_names_the_train_command(tmp_path):
    with pytest.raises(bcollect.CollectError, match="data_collection.block train"):
        bcollect.collect(episodes=1, out=tmp_path, policy=tmp_path / "nope.safetensors", progress=False)


def test_learning_curve_figure(tmp_path):
    from data_collection.block.__main__ import main
    from data_collection.block.curve import plot_runs

    run = tmp_path / "run"
    run.mkdir()
    (run / "eval.jsonl").write_text("".join(json.dumps({"steps": s, "wall_s": 60.0 * s / 1000, "success": x,
                                                        "n_episodes": 100}) + "\n"
                                            for s, x in [(1000, 0.0), (2000, 0.1), (3000, 0.3)]))
    out = plot_runs([run], tmp_path / "curve.png")
    import matplotlib.image

    assert matplotlib.image.imread(out).shape[0] > 100
    assert main(["curve", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]) == 2


def test_the_collectors_spec_is_the_tasks():
    """data_collection imports no bench: the collector's own copy of the block facts must say what the task does
    (the rule's text is part of a collected set's recipe, so of every block model key)."""
    from bench.tasks import block as task_block
    from data_collection.block import spec

    assert (spec.ENV_ID, spec.MAX_STEPS, spec.DATASET_ID) == (BLOCK_FULL.env_id, BLOCK_FULL.max_episode_steps,
                                                             BLOCK_FULL.dataset_id)
    assert spec.SUCCESS_RULE == BLOCK_FULL.rule.describe() == "BlockRotated(rot_tol=0.1) at the final step"
    rng = np.random.default_rng(0)
    for _ in range(200):
        goal = task_block.yaw_quat(rng.uniform(-np.pi, np.pi))
        yaws = rng.uniform(-np.pi, np.pi, size=3)
        yaws[-1] = task_block.quat_yaw(goal) + rng.uniform(-0.15, 0.15)  # near the 0.1 rad threshold
        achieved = np.zeros((3, 7))
        achieved[:, 3:7] = [task_block.yaw_quat(y) for y in yaws]
        obs = {"achieved_goal": achieved}
        assert spec.rotated_at_final_step(achieved, goal) == BLOCK_FULL.rule.evaluate(obs, {"quat": goal})
