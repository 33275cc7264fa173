"""Adroit datasets in Minari format: DAPG rollouts, resume, human demos, the minari source, the CLI."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_collection import adroit, minari_io
from data_collection.adroit_specs import ADROIT_SPECS
from data_collection.minari_io import DatasetError
from data_collection.rollout import RolloutConfig, chunk_name, collect_chunks
from tests import REPO_ROOT

REPO = REPO_ROOT
DAPG_DIR = Path(os.environ.get("HAND_DAPG_DIR") or (REPO / ".." / "shared" / "data" / "hand_dapg")).resolve()
needs_data = pytest.mark.skipif(
    not (DAPG_DIR / "policies").is_dir(),
    reason=f"hand_dapg files not found at {DAPG_DIR} (set HAND_DAPG_DIR to the folder with policies/)",
)


def _episodes(dataset):
    return [dataset[i] for i in range(dataset.total_episodes)]


@pytest.fixture(scope="module")
def door20(tmp_path_factory):
    """20 sampled-action door episodes, 2 workers, 2 chunks."""
    if not (DAPG_DIR / "policies").is_dir():
        pytest.skip(f"hand_dapg files not found at {DAPG_DIR}")
    root = tmp_path_factory.mktemp("minari_root")
    out = adroit.build_dapg("door", episodes=20, seed=0, root=root, dapg_dir=DAPG_DIR, workers=2, chunk_size=10,
                            progress=False)
    return root, out


@needs_data
def test_dapg_door_set_loads_offline_with_provenance(door20, monkeypatch):
    import minari

    root, out = door20
    assert not (root / ".partial").exists(), "the work folder is removed once the dataset is complete"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset("dexbench/door/dapg-expert-v0")
    assert ds.total_episodes == 20 and ds.total_steps == 4000
    meta = ds.storage.metadata
    prov = meta["dexbench_provenance"]
    assert prov["source"] == "dapg" and prov["seed"] == 0 and prov["n_episodes"] == 20
    assert prov["deterministic"] is False and prov["reward_convention"] == "d4rl"
    assert prov["unstable_episodes"] == []
    assert prov["policy_sha256"] == "288dd2131b905e40852d9eb032595bb9b3aa90b0502e9341e6b0e128b803478f"
    assert prov["versions"]["mujoco"] and prov["versions"]["minari"] == "0.5.4"
    assert "data_collection" in prov["command_line"] or "pytest" in prov["command_line"]
    assert meta["ref_min_score"] == ADROIT_SPECS["door"].ref_min_score
    assert meta["ref_max_score"] == ADROIT_SPECS["door"].ref_max_score
    spec = ADROIT_SPECS["door"]
    eps = _episodes(ds)
    success = np.mean([spec.d4rl_episode_success(ep.infos["success"]) for ep in eps])
    assert success >= 0.9 and prov["stats_d4rl_reward"]["success_rate_d4rl_rule"] == success
    ep = eps[0]
    assert ep.observations.shape == (201, 39) and ep.actions.shape == (200, 28)
    assert np.all(np.abs(ep.actions) <= 1.0)
    assert not ep.terminations.any() and ep.truncations[-1] and not ep.truncations[:-1].any()
    assert ep.infos["success"].shape == (200,) and ep.infos["success"].dtype == bool
    assert {k: v.shape for k, v in ep.infos["state"].items()} == {
        "qpos": (201, 30), "qvel": (201, 30), "door_body_pos": (201, 3)}
    # the recovered env replays the stored actions to the stored data; rewards are the D4RL correction of raw ones
    env = ds.recover_environment()
    assert ds.recover_environment(eval_env=True).spec.max_episode_steps == 200
    seed = int(ds.storage.get_episode_metadata([3]).__iter__().__next__()["seed"])
    assert seed == 3
    ep = eps[3]
    obs, _ = env.reset(seed=seed)
    np.testing.assert_array_equal(obs, ep.observations[0])
    raw = []
    for t, a in enumerate(ep.actions):
        obs, r, *_ = env.step(a)
        raw.append(r)
        np.testing.assert_array_equal(obs, ep.observations[t + 1])
    np.testing.assert_allclose(ep.rewards, spec.d4rl_reward(np.array(raw), ep.observations[1:]), rtol=0, atol=1e-12)
    assert not np.allclose(ep.rewards, raw)
    state0 = {k: v[0] for k, v in ep.infos["state"].items()}
    obs, _ = env.reset(seed=0, options={"initial_state_dict": state0})
    np.testing.assert_allclose(obs, ep.observations[0], atol=1e-12)


@needs_data
def test_load_adroit_dataset_auto(door20, tmp_path):
    root, _ = door20
    ds = adroit.load_adroit_dataset("door", root=root)
    assert ds.spec.dataset_id == "dexbench/door/dapg-expert-v0"
    assert adroit.load_adroit_dataset("door", source="dapg", root=root).total_episodes == 20
    with pytest.raises(DatasetError, match=r"python -m data_collection\.adroit --task hammer --source dapg"):
        adroit.load_adroit_dataset("hammer", root=tmp_path)
    with pytest.raises(ValueError, match="valid"):
        adroit.load_adroit_dataset("kitchen", root=tmp_path)


@needs_data
def test_refuses_to_overwrite_without_force(door20, capsys):
    root, _ = door20
    rc = adroit.main(["--task", "door", "--episodes", "21", "--out", str(root), "--dapg-dir", str(DAPG_DIR),
                      "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "--force" in err[0]


@needs_data
def test_rerunning_a_finished_build_is_a_no_op(door20, capsys):
    root, _ = door20
    data = next(root.glob("**/main_data.hdf5"))
    before = data.stat().st_mtime_ns
    meta = json.loads((data.parent / "metadata.json").read_text())["dexbench_provenance"]
    rc = adroit.main(["--task", "door", "--episodes", str(meta["n_episodes"]), "--seed", str(meta["seed"]),
                      "--out", str(root), "--dapg-dir", str(DAPG_DIR), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "already built" in out and data.stat().st_mtime_ns == before


@needs_data
def test_resume_reuses_chunks_and_matches_uninterrupted_run(tmp_path, capfd):
    from data_collection.dapg import load_policy

    kw = dict(episodes=12, seed=7, dapg_dir=DAPG_DIR, workers=1, chunk_size=4, progress=False)
    full = adroit.build_dapg("door", root=tmp_path / "a", **kw)
    assert full["chunks"]["generated"] == 3 and full["chunks"]["reused"] == 0
    # an "interrupted" run: two of three chunks finished, one half-written temp file and one corrupt chunk
    root_b = tmp_path / "b"
    dataset_id = adroit.dapg_dataset_id("door")
    partial = minari_io.partial_path(root_b, dataset_id)
    policy = load_policy("door", DAPG_DIR)
    cfg = RolloutConfig("door", 7, 12, False, policy.sha256, 4)
    collect_chunks(cfg, policy, partial, workers=1, progress=False, only=[0, 2])
    (partial / f".{chunk_name(4, 8)}.tmp123.npz").write_bytes(b"half")
    mtimes = {p.name: p.stat().st_mtime_ns for p in partial.glob("chunk_*.npz")}
    assert sorted(mtimes) == [chunk_name(0, 4), chunk_name(8, 12)]
    resumed = adroit.build_dapg("door", root=root_b, **kw)
    assert not (root_b / ".partial").exists()
    assert resumed["chunks"]["reused"] == 2 and resumed["chunks"]["generated"] == 1
    a = _episodes(minari_io.load_local(dataset_id, tmp_path / "a"))
    b = _episodes(minari_io.load_local(dataset_id, root_b))
    for ea, eb in zip(a, b, strict=True):
        for field in ("observations", "actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(ea, field), getattr(eb, field))
        np.testing.assert_array_equal(ea.infos["success"], eb.infos["success"])
        for k in ea.infos["state"]:
            np.testing.assert_array_equal(ea.infos["state"][k], eb.infos["state"][k])
    # neither the number of workers nor the chunk size changes what an episode holds
    adroit.build_dapg("door", root=tmp_path / "c", **{**kw, "workers": 2, "chunk_size": 5})
    c = _episodes(minari_io.load_local(dataset_id, tmp_path / "c"))
    for ea, ec in zip(a, c, strict=True):
        np.testing.assert_array_equal(ea.observations, ec.observations)
        np.testing.assert_array_equal(ea.actions, ec.actions)
    # a chunk that fails to load is reported by name and regenerated
    collect_chunks(cfg, policy, partial, workers=1, progress=False, only=[1])
    bad = partial / chunk_name(4, 8)
    bad.write_bytes(b"PK\x03\x04 garbage")
    capfd.readouterr()
    res = collect_chunks(cfg, policy, partial, workers=1, progress=False, only=[1])
    assert res["regenerated"] == [bad.name] and bad.name in capfd.readouterr().err
    # chunks made with another configuration (here: another seed) are never mixed in
    cfg2 = RolloutConfig("door", 8, 12, False, policy.sha256, 4)
    res = collect_chunks(cfg2, policy, partial, workers=1, progress=False, only=[1])
    assert res["reused"] == 0 and res["generated"] == 1


@needs_data
def test_pen_uses_100_step_episodes_and_keeps_target(tmp_path):
    out = adroit.build_dapg("pen", episodes=3, root=tmp_path, dapg_dir=DAPG_DIR, workers=1, deterministic=True,
                            progress=False)
    assert out["dataset_id"] == "dexbench/pen/dapg-expert-det-v0"
    ds = minari_io.load_local(out["dataset_id"], tmp_path)
    assert ds.total_steps == 300
    ep = ds[0]
    assert ep.observations.shape == (101, 45) and ep.actions.shape == (100, 24)
    assert ep.infos["state"]["desired_orien"].shape == (101, 4)
    assert ds.recover_environment().spec.max_episode_steps == 100
    assert ds.recover_environment(eval_env=True).spec.max_episode_steps == 100
    assert ds.storage.metadata["dexbench_provenance"]["deterministic"] is True


@needs_data
def test_relocate_state_has_target_and_env_reward_option(tmp_path):
    out = adroit.build_dapg("relocate", episodes=2, root=tmp_path, dapg_dir=DAPG_DIR, workers=1, reward="env",
                            progress=False)
    ds = minari_io.load_local(out["dataset_id"], tmp_path)
    ep = ds[1]
    assert ep.infos["state"]["target_pos"].shape == (201, 3)
    assert ds.storage.metadata["dexbench_provenance"]["reward_convention"] == "env"
    env = ds.recover_environment()
    env.reset(seed=1)
    raw = [env.step(a)[1] for a in ep.actions[:20]]
    np.testing.assert_allclose(ep.rewards[:20], raw, atol=1e-12)


@needs_data
def test_human_demos_replay_to_their_recorded_success(tmp_path):
    out = adroit.build_human(root=tmp_path, dapg_dir=DAPG_DIR)
    ds = minari_io.load_local("dexbench/door/human-v0", tmp_path)
    assert ds.total_episodes == 25 and ds.total_steps == 6729
    reports = out["replay"]
    assert sum(r["recorded_success"] for r in reports) == 6
    for k, r in enumerate(reports):
        assert r["replay_success"] == r["recorded_success"], f"demo {k}"
        assert r["start_error"] < 1e-6, f"demo {k}"
        assert r["replay_obs_abs_err_median"] < 2e-3, f"demo {k}: {r}"
    prov = ds.storage.metadata["dexbench_provenance"]
    assert prov["n_demos_d4rl_success_recorded"] == prov["n_demos_d4rl_success_replayed"] == 6
    spec = ADROIT_SPECS["door"]
    from data_collection.dapg import load_demos

    demos, _ = load_demos("door", DAPG_DIR)
    for k in (0, 11):
        ep, demo = ds[k], demos[k]
        T = len(demo["observations"])
        assert ep.observations.shape == (T + 1, 39) and ep.actions.shape == (T, 28)
        np.testing.assert_array_equal(ep.observations[:T], demo["observations"])
        np.testing.assert_array_equal(ep.rewards, demo["rewards"])
        assert ep.infos["state"]["qpos"].shape == (T + 1, 30)
        # the replayed states track the recorded observations (hinge, latch, arm joints)
        qpos = ep.infos["state"]["qpos"][:T]
        np.testing.assert_allclose(qpos[:, 28], demo["observations"][:, 28], atol=0.03)
        assert np.median(np.abs(qpos[:, 1:28] - demo["observations"][:, 0:27])) < 2e-3
    assert sum(spec.d4rl_episode_success(ds[k].infos["success"]) for k in range(25)) == 6


def test_minari_source_offline_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("DEXBENCH_OFFLINE", "1")
    with pytest.raises(DatasetError) as err:
        adroit.load_adroit_dataset("door", source="minari", root=tmp_path)
    msg = str(err.value)
    assert "minari download D4RL/door/expert-v2" in msg and "--source dapg" in msg and "\n" not in msg
    # a failure inside minari's own download is turned into the same error
    import minari

    monkeypatch.delenv("DEXBENCH_OFFLINE")
    monkeypatch.setattr(minari_io, "_hub_reachable", lambda timeout=5.0: True)

    def no_net(*a, **k):
        raise ConnectionError("Name or service not known")

    monkeypatch.setattr(minari, "download_dataset", no_net)
    with pytest.raises(DatasetError, match=r"minari download D4RL/door/expert-v2.*ConnectionError"):
        minari_io.load_or_download("D4RL/door/expert-v2", tmp_path)


def _cli(*args, env_extra=None):
    env = {**os.environ, "DEXBENCH_OFFLINE": "1", **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "data_collection.adroit", *args], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=120)


@pytest.mark.parametrize("args, needle", [
    (["--task", "kitchen"], "valid tasks: door, hammer, pen, relocate"),
    (["--task", "door", "--episodes", "0"], "--episodes must be positive"),
    (["--task", "door", "--seed", "-3"], "--seed must be non-negative"),
    (["--task", "door", "--source", "youtube"], "valid sources"),
    (["--task", "hammer", "--source", "human"], "door only"),
    (["--task", "door", "--source", "minari", "--split", "expert"], "minari download D4RL/door/expert-v2"),
    (["--task", "pen", "--hold-fraction", "0.5"], "--task door --source dapg only"),
    (["--task", "door", "--hold-fraction", "1.5"], "--hold-fraction must be in [0, 1]"),
    (["--task", "door", "--hold-fraction", "0.5", "--hold-goals", "60", "40"], "0 < LO <= HI"),
])
def test_cli_user_errors_are_one_line(tmp_path, args, needle):
    proc = _cli(*args, "--out", str(tmp_path))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1 and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_missing_policy_files_is_one_line(tmp_path):
    proc = _cli("--task", "door", "--out", str(tmp_path / "out"),
                env_extra={"HAND_DAPG_DIR": str(tmp_path / "empty"), "DEXBENCH_CACHE": str(tmp_path / "cache"),
                           "http_proxy": "http://127.0.0.1:9", "https_proxy": "http://127.0.0.1:9"})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert "--dapg-dir" in lines[0] and "HAND_DAPG_DIR" in lines[0] and "Traceback" not in proc.stderr


@needs_data
def test_cli_writes_dataset(tmp_path):
    proc = _cli("--task", "door", "--episodes", "2", "--deterministic", "--workers", "1", "--out", str(tmp_path),
                "--dapg-dir", str(DAPG_DIR), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((tmp_path / "dexbench/door/dapg-expert-det-v0/data/metadata.json").read_text())
    prov = meta["dexbench_provenance"]
    assert prov["command_line"].startswith("python -m data_collection.adroit --task door")
    assert prov["stats_d4rl_reward"]["success_rate_d4rl_rule"] == 1.0


@needs_data
def test_door_holds_stop_the_door_short_and_are_recorded(tmp_path):
    from data_collection.rollout import DoorHold

    hold = DoorHold(fraction=0.75, goal_lo_deg=40.0, goal_hi_deg=60.0)
    out = adroit.build_dapg("door", episodes=8, seed=0, root=tmp_path, dapg_dir=DAPG_DIR, workers=1, chunk_size=8,
                            progress=False, hold=hold)
    assert out["dataset_id"] == "dexbench/door/dapg-expert-hold-v0"
    prov = json.loads((Path(out["path"]) / "data" / "metadata.json").read_text())["dexbench_provenance"]
    goals, steps = prov["hold_goals_deg"], prov["hold_steps"]
    assert prov["hold"]["fraction"] == 0.75 and len(goals) == len(steps) == 8
    assert goals == [None if hold.draw(i) is None else round(np.degrees(hold.draw(i)), 2) for i in range(8)]
    ds = minari_io.load_local(out["dataset_id"], tmp_path)
    plain = adroit.build_dapg("door", episodes=8, seed=0, root=tmp_path, dapg_dir=DAPG_DIR, workers=1,
                              chunk_size=8, progress=False)
    plain_ds = minari_io.load_local(plain["dataset_id"], tmp_path)
    for i, (g, s) in enumerate(zip(goals, steps)):
        ep, ref = ds[i], plain_ds[i]
        if g is None:  # a full swing is the plain set's episode
            assert s == -1 and np.array_equal(ep.actions, ref.actions)
            continue
        assert s > 0 and np.array_equal(ep.actions[:s], ref.actions[:s])  # the same expert until the hold
        assert (ep.actions[s:] == ep.actions[s - 1]).all()  # then its last action, repeated
        assert np.degrees(ep.observations[-1, 28]) < 75.0  # the door stops short of the swing (about 88)
    assert sum(g is not None for g in goals) >= 4
    again = adroit.build_dapg("door", episodes=8, seed=0, root=tmp_path, dapg_dir=DAPG_DIR, progress=False,
                              hold=hold)
    assert again.get("already_built")
    with pytest.raises(DatasetError, match="already exists"):
        adroit.build_dapg("door", episodes=8, seed=0, root=tmp_path, dapg_dir=DAPG_DIR, progress=False,
                          hold=DoorHold(fraction=0.5), dataset_id=out["dataset_id"])
