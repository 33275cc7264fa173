"""methods.provenance: the one dirty rule, the one machine dict and the one record writer that perf, the diagnostics
and the other CLIs use."""
from __future__ import annotations

import ast
import json
import subprocess
from pathlib import Path

import pytest

from methods import provenance

REPO = Path(__file__).resolve().parents[3]


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True,
                   capture_output=True)


def test_dirty_counts_untracked_files_but_not_ignored_ones(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / ".gitignore").write_text("out/\n")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "one")
    monkeypatch.setattr(provenance, "REPO", repo)
    head = provenance.git_commit()
    assert len(head["commit"]) == 40 and head["dirty"] is False
    (repo / "out").mkdir()
    (repo / "out" / "record.json").write_text("{}")  # an ignored output: still clean
    assert provenance.git_commit()["dirty"] is False
    (repo / "b.py").write_text("y = 2\n")  # an untracked module can change what runs
    assert provenance.git_commit()["dirty"] is True
    (repo / "b.py").unlink()
    (repo / "a.py").write_text("x = 2\n")
    assert provenance.git_commit()["dirty"] is True
    monkeypatch.setattr(provenance, "REPO", tmp_path)  # not a checkout
    assert provenance.git_commit() == {"commit": "unknown", "dirty": None}


def test_write_record_to_a_file_and_to_stdout(tmp_path, capsys):
    path = provenance.write_record({"rows": [1, 2], "git": "kept"}, tmp_path / "sub" / "rec.json",
                                   module="bench.diagnostics.toy", argv=["--goal", "open 90"])
    rec = json.loads(path.read_text())
    assert rec["command_line"] == "python -m bench.diagnostics.toy --goal 'open 90'"
    assert rec["git"] == "kept" and rec["rows"] == [1, 2]  # the record's own keys win
    assert {"platform", "nproc", "torch_threads", "device", "device_name", "hostname"} <= set(rec["machine"])
    assert rec["versions"]["python"] and list(rec)[:4] == ["command_line", "git", "machine", "versions"]
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    assert capsys.readouterr().out == ""
    assert provenance.write_record({"rows": []}, None, module="m", argv=[]) is None
    printed = json.loads(capsys.readouterr().out)
    assert printed["rows"] == [] and printed["command_line"] == "python -m m" and "commit" in printed["git"]
    assert provenance.write_record({"rows": []}, None, module="m", argv=[], to_stdout=False) is None
    assert capsys.readouterr().out == ""
    with pytest.raises(ValueError):
        provenance.write_record({"x": float("nan")}, tmp_path / "nan.json", module="m", argv=[], allow_nan=False)


def _calls(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {f"{n.func.value.id}.{n.func.attr}" for n in ast.walk(tree) if isinstance(n, ast.Call)
            and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name)}


def test_perf_and_diagnostics_build_no_provenance_of_their_own():
    """No hand-built machine dict and no git_info of their own in these packages: methods.provenance gives both."""
    for pkg in ("bench/perf", "bench/diagnostics"):
        for path in sorted((REPO / pkg).glob("*.py")):
            assert "git_info" not in path.read_text(), path
            hand = {"platform.platform", "platform.processor", "platform.node"} & _calls(path)
            assert not hand, (path, hand)
