"""Validation of candidate guidance code: the static allow-list here, the dummy-batch run in a sandbox process.

1. ``check_guidance_source(code, pure=True)`` (``methods.guidance.static_check``; the allow-list with the no-in-place
   rules): a file with any problem is refused and *never executed*.
2. Only then the code goes to a separate worker process (``_worker.py``) that loads it in the restricted namespace
   and runs ``UserGuide.validate`` on dummy batches of two shapes (3 plans x 8 steps, 2 x 5), twice each (the
   second call uses the adaptive scales the first stored), then once as the planner checks a guide file it
   loads (3 x 8, all-zero goal), with a stand-in dynamics model that depends on states and actions: one finite
   float reward per plan, a non-zero finite gradient w.r.t. the states, the actions part of the graph, the
   inputs (values and version counters), ``self`` and ``self.problem`` unchanged.
3. The wall-clock limit is enforced from outside: a job that runs past ``time_limit`` seconds gets the worker
   killed (a fresh one is started for the next job). The worker's address space is capped (``memory_mb``).
"""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field

from methods.guidance.user import check_guidance_source
from methods.provenance import REPO

SHAPES = ((3, 8), (2, 5))
CALLS = 2
STARTUP_LIMIT_S = 180.0
STATIC_CHECK = ("static allow-list: imports only torch/math/numpy, no file/network/process/dunder access, "
                "no exec/eval, no while/try/class, no in-place writes")

__all__ = ["STATIC_CHECK", "ValidationReport", "Validator", "ValidatorError"]


class ValidatorError(RuntimeError):
    """The sandbox worker itself could not be started (an installation problem, not the candidate's fault)."""


@dataclass
class ValidationReport:
    ok: bool
    # ok | no-code | static | load | runtime | shape | non-finite | differentiability | in-place | timeout | crash
    stage: str
    problems: list[dict] = field(default_factory=list)  # {line, col, reason}
    checks: list[str] = field(default_factory=list)  # what passed
    executed: bool = False  # whether any of the code ran (in the sandbox, on dummy data)
    wall_s: float | None = None
    time_limit_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def reason(self) -> str:
        return self.problems[0]["reason"] if self.problems else ""

    def summary(self) -> str:
        if self.ok:
            return "passed"
        first = self.problems[0] if self.problems else {"line": 0, "reason": "unknown"}
        at = f"line {first['line']}: " if first.get("line") else ""
        more = f" (+{len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        return f"{self.stage}: {at}{first['reason']}{more}"


class Validator:
    """Validates candidate sources for one or more tasks; owns the sandbox worker (started on first use).
    Use as a context manager, or call ``close()``."""

    def __init__(self, *, time_limit: float = 10.0, memory_mb: int = 2048, startup_limit: float = STARTUP_LIMIT_S):
        self.time_limit = float(time_limit)
        self.memory_mb = int(memory_mb)
        self.startup_limit = float(startup_limit)
        self._proc: subprocess.Popen | None = None
        self._lines: queue.Queue | None = None
        self._stderr = None
        self._jobs = 0
        self.starts = 0  # how many worker processes were started (tests, cost accounting)

    # ---- lifecycle -----------------------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        p, self._proc = self._proc, None
        if p is not None:
            try:
                p.stdin.close()
                p.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                p.kill()
                p.wait()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def _kill(self) -> None:
        p, self._proc = self._proc, None
        if p is not None:
            p.kill()
            p.wait()

    def _start(self) -> None:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
        if self._stderr is None:
            self._stderr = tempfile.TemporaryFile(mode="w+")
        p = subprocess.Popen([sys.executable, "-m", "bench.llm_guidance._worker", "--memory-mb",
                              str(self.memory_mb)], cwd=str(REPO), env=env, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1)
        lines: queue.Queue = queue.Queue()

        def pump(stream, q):
            for line in stream:
                q.put(line)
            q.put(None)

        threading.Thread(target=pump, args=(p.stdout, lines), daemon=True).start()
        self._proc, self._lines = p, lines
        self.starts += 1
        ready = self._read(self.startup_limit)
        if not (isinstance(ready, dict) and ready.get("ready")):
            tail = self._stderr_tail()
            self._kill()
            raise ValidatorError(f"the validation worker did not start ({ready}): {tail[-300:]}")

    def _read(self, timeout: float):
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            return "timeout"
        if line is None:
            return "eof"
        try:
            return json.loads(line)
        except ValueError:
            return f"bad line {line[:200]!r}"

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        tail = self._stderr.read()[-600:]
        self._stderr.seek(0, 2)
        return " ".join(tail.split())

    # ---- validation ----------------------------------------------------------------------------------------
    def static(self, code: str, filename: str = "guidance.py") -> ValidationReport | None:
        problems = check_guidance_source(code, filename, pure=True)
        if not problems:
            return None
        return ValidationReport(False, "static", [{"line": p.line, "col": p.col, "reason": p.reason}
                                                  for p in problems], [], executed=False)

    def validate(self, code: str | None, task_id: str, filename: str = "guidance.py") -> ValidationReport:
        """Static check, then (only if it passes) the sandboxed dummy-batch run under the time limit."""
        if code is None:
            return ValidationReport(False, "no-code", [{"line": 0, "col": 0, "reason": "the reply contained no "
                                                        "Python code block defining guidance_fn"}])
        refused = self.static(code, filename)
        if refused is not None:
            return refused
        if self._proc is None or self._proc.poll() is not None:
            self._start()
        self._jobs += 1
        job = {"id": self._jobs, "source": code, "filename": filename, "task": task_id,
               "shapes": [list(s) for s in SHAPES], "calls": CALLS}
        t0 = time.monotonic()
        try:
            self._proc.stdin.write(json.dumps(job) + "\n")
            self._proc.stdin.flush()
        except OSError:
            pass  # the worker died; reading reports it
        res = self._read(self.time_limit)
        wall = round(time.monotonic() - t0, 4)
        if res == "timeout":
            self._kill()
            return ValidationReport(False, "timeout", [{"line": 0, "col": 0, "reason": (
                f"guidance_fn did not finish within the {self.time_limit:g} s time limit on the validation "
                f"batches ({' and '.join(f'{b} plans x {h} steps' for b, h in SHAPES)}); it was stopped")}],
                executed=True, wall_s=wall, time_limit_s=self.time_limit)
        if not isinstance(res, dict):
            tail = self._stderr_tail()
            self._kill()
            return ValidationReport(False, "crash", [{"line": 0, "col": 0, "reason": (
                f"the sandbox process died while running the code ({res}); {tail[-300:]}")}],
                executed=True, wall_s=wall, time_limit_s=self.time_limit)
        passed = [STATIC_CHECK] + (["loaded in the restricted namespace"] if res.get("stage") != "load" else [])
        passed += list(res.get("checks", []))
        if res.get("ok"):
            passed.append(f"finished in {res.get('wall_s')} s (limit {self.time_limit:g} s)")
        return ValidationReport(bool(res.get("ok")), str(res.get("stage")), list(res.get("problems", [])), passed,
                                executed=bool(res.get("executed", True)), wall_s=res.get("wall_s"),
                                time_limit_s=self.time_limit)
