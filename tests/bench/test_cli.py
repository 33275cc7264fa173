"""The `dexbench` console script: one entry point over the module commands."""
from __future__ import annotations

import sys
import tomllib

from bench import cli
from tests import REPO_ROOT


def test_dexbench_help_lists_the_subcommands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for cmd in ("run", "sweep", "report", "tasks", "data adroit", "data block", "diag gates", "gpu-smoke"):
        assert f"dexbench {cmd}" in out


def test_console_script_is_declared_and_dispatches(capsys):
    scripts = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"dexbench": "bench.cli:main"}
    argv = list(sys.argv)
    assert cli.main(["tasks"]) == 0 and "door_open30" in capsys.readouterr().out
    assert sys.argv == argv  # the dispatch names the subcommand for argparse, then gives sys.argv back
    assert cli.main(["nope"]) == 2 and "valid: run, sweep" in capsys.readouterr().err
    assert cli.main(["diag"]) == 2 and "gates" in capsys.readouterr().err
