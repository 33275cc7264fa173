"""bench.diagnostics.compare_records: identical episodes pass whatever their timings; any other field fails."""
import json

from bench.diagnostics.compare_records import differences, main


def _rec(**ep):
    base = {"seed": 3, "success": True, "ghost_l2": 1.5, "plan_ms": [10.0], "plan_ms_mean": 10.0}
    return {"git": {"commit": "abc"}, "episodes": [{**base, **ep}]}


def test_timings_are_ignored_and_other_fields_are_not(tmp_path):
    assert differences(_rec(), _rec(plan_ms=[99.0], plan_ms_mean=99.0)) == []
    assert differences(_rec(), _rec(ghost_l2=1.5000001)) == ["episode 0 (seed 3): ghost_l2"]
    assert differences(_rec(), {"episodes": []}) == ["1 episodes against 0"]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_rec()))
    b.write_text(json.dumps(_rec(success=False)))
    assert main([str(a), str(a)]) == 0 and main([str(a), str(b)]) == 1
