"""bench.report.block_rotation: start and final rotation errors of stored block cells, on real env resets."""
from __future__ import annotations

import json

import numpy as np

from bench.evaluation import episode_seed
from bench.report import block_rotation as br
from bench.sweep.store import Store
from bench.tasks import get_task


def _episodes(task, where: str, n: int = 3) -> list[dict]:
    out = []
    for i in range(n):
        seed = episode_seed(0, i, "test")
        env = task.make_env()
        try:
            obs, _ = env.reset(seed=seed)
        finally:
            env.close()
        goal = obs["desired_goal"][3:7]
        final = goal if where == "goal" else obs["achieved_goal"][3:7]
        out.append({"seed": seed, "success": where == "goal", "goal": goal.tolist(),
                    "final_goal_quantity": final.tolist()})
    return out


def test_untouched_block_scores_its_start_and_a_solved_one_zero(tmp_path, capsys):
    task = get_task("block_half")
    still, solved = _episodes(task, "start"), _episodes(task, "goal")
    s = br.summarise(task, still)
    assert s["start_error_median"] > 0.3  # random start and goal yaw: the test can fail
    assert np.isclose(s["final_error_median"], s["start_error_median"], atol=1e-6)
    assert s["final_closer_than_start"] == 0.0 and abs(s["median_reduction"]) < 1e-6
    g = br.summarise(task, solved)
    assert g["final_error_median"] < 1e-3 and g["final_closer_than_start"] == 1.0 and g["success"] == 1.0
    assert s["tipped_over_45deg"] == 0.0 and s["final_tilt_median_deg"] < 20  # the block rests flat at reset
    upside_down = [{**e, "final_goal_quantity": [0.0, 1.0, 0.0, 0.0]} for e in still]  # pi about x
    assert br.summarise(task, upside_down)["tipped_over_45deg"] == 1.0

    store = Store(tmp_path / "store")
    for key, method, eps in (("k1", "still", still), ("k2", "solver", solved)):
        store.put(key, {"method": method, "task": "block_half", "model_key": "m" + key, "episodes": eps,
                        "eval_config": {"split": "test"}})
    store.put("k3", {"method": "other", "task": "pen_half", "model_key": "m", "episodes": []})
    assert br.main(["--store", str(tmp_path / "store"), "--methods", "solver"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["solver (mk2, test split)"] and out["solver (mk2, test split)"]["success"] == 1.0
    assert br.main(["--store", str(tmp_path / "empty")]) == 2
