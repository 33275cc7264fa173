"""bench.report.relocate_ball: where stored relocate cells' balls started and ended, on real env resets."""
from __future__ import annotations

import json

import numpy as np

from bench.evaluation import episode_seed
from bench.report import relocate_ball as rb
from bench.sweep.store import Store
from bench.tasks import get_task


def _episodes(task, where: str, n: int = 4) -> list[dict]:
    out = []
    env = task.make_env()
    try:
        for i in range(n):
            seed = episode_seed(0, i, "test")
            obs, info = env.reset(seed=seed)
            target = np.asarray(info["goal"]["target_pos"])
            ball_minus_target = {"start": obs[36:39], "goal": np.zeros(3),
                                 "right": np.array([0.15, 0.0, 0.25]) - target,
                                 "floor": np.array([0.0, 0.0, -0.5]) - target}[where]
            out.append({"seed": seed, "success": where == "goal", "goal": target.tolist(),
                        "final_goal_quantity": np.asarray(ball_minus_target).tolist()})
    finally:
        env.close()
    return out


def test_untouched_ball_scores_its_start_and_where_balls_end(tmp_path, capsys):
    task = get_task("relocate_half")
    still = rb.summarise(task, _episodes(task, "start"))
    assert still["start_dist_median"] > 0.1  # the ball starts on the table, the target is in the air
    assert np.isclose(still["final_dist_median"], still["start_dist_median"], atol=1e-6)
    assert still["final_closer_than_start"] == 0.0 and still["final_resting_on_table"] == 1.0
    assert still["final_lifted"] == 0.0 and still["final_off_table"] == 0.0
    assert still["final_on_train_side"] == still["start_on_train_side"]
    solved = rb.summarise(task, _episodes(task, "goal"))
    assert solved["final_dist_median"] < 1e-9 and solved["final_closer_than_start"] == 1.0
    assert solved["final_lifted"] == 1.0 and solved["final_lifted_on_test_side"] == 1.0  # test targets: x < 0
    right = rb.summarise(task, _episodes(task, "right"))
    assert right["final_lifted_on_train_side"] == 1.0 and np.isclose(right["final_ball_x_median_lifted"], 0.15)
    assert rb.summarise(task, _episodes(task, "floor"))["final_off_table"] == 1.0

    store = Store(tmp_path / "store")
    store.put("k1", {"method": "solver", "task": "relocate_half", "model_key": "m1",
                     "episodes": _episodes(task, "goal", 2), "eval_config": {"split": "test"}})
    store.put("k2", {"method": "other", "task": "pen_half", "model_key": "m", "episodes": []})
    assert rb.main(["--store", str(tmp_path / "store")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["solver (m1, test split)"] and out["solver (m1, test split)"]["success"] == 1.0
    assert rb.main(["--store", str(tmp_path / "empty")]) == 2


def test_run_records_are_read_and_a_bad_one_is_named(tmp_path, capsys):
    import pytest

    task = get_task("relocate_half")
    rec = {"method": "solver", "task": "relocate_half", "checkpoint": {"key": "m9"},
           "eval_config": {"split": "train_side"}, "episodes": _episodes(task, "start", 2)}
    good, bad = tmp_path / "run.json", tmp_path / "bad.json"
    good.write_text(json.dumps(rec))
    bad.write_text("{not json")
    assert rb.main(["--records", str(good)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["solver (m9, train_side split)"] and out["solver (m9, train_side split)"]["episodes"] == 2
    with pytest.raises(SystemExit, match="bad.json is not a bench.run record"):
        rb.main(["--records", str(good), str(bad)])
