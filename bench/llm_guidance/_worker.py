"""The sandbox process that runs candidate guidance code on dummy batches (``python -m bench.llm_guidance._worker``).

Started by ``validate.Validator``; never run by hand. Protocol: JSON lines. It prints ``{"ready": ...}`` once the
imports are done (so import time does not count against a candidate's time limit), then answers each job line
``{"id", "source", "filename", "task", "shapes", "calls"}`` with one result line. The parent kills it when a job
runs past the time limit. Its address space is capped (``--memory-mb`` above what the imports use), so a
candidate that allocates huge tensors fails with an out-of-memory error instead of taking the machine down.
Guidance code that prints writes to stderr: the protocol has its own file descriptor.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
import traceback


def _limit_memory(extra_mb: int) -> str:
    try:
        import resource

        with open("/proc/self/status") as f:
            vm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
        limit = vm + int(extra_mb) * 2**20
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
        return f"address space capped at {limit / 2**30:.1f} GiB ({extra_mb} MiB above the imports)"
    except (ImportError, OSError, ValueError, StopIteration) as e:  # not Linux: no cap
        return f"no memory cap ({type(e).__name__})"


_PROBLEMS: dict = {}


def _problem(task_id: str):
    import torch

    from bench.problem import planning_problem
    from bench.tasks import get_task

    if task_id not in _PROBLEMS:
        task = get_task(task_id)
        goal = torch.as_tensor(task.goal_vector(task.sample_goal_for_seed(0)), dtype=torch.float32)
        _PROBLEMS[task_id] = (planning_problem(task), goal)
    return _PROBLEMS[task_id]


def _dummy_dynamics(problem):
    """A fixed random stand-in with the learned model's contract: ``(s (..,S), a (..,A)) -> s' (..,S)``, whose
    output depends on both (so the gradient w.r.t. the actions is measurable through it)."""
    import torch

    g = torch.Generator().manual_seed(1)
    n = problem.obs_dim + problem.action_dim
    w = torch.randn(n, problem.obs_dim, generator=g) / (4.0 * math.sqrt(n))

    def dyn(s, a):
        return s + torch.tanh(torch.cat([s, a], dim=-1) @ w)

    return dyn


def _snapshot(self_obj, problem) -> dict:
    return {
        "self": {k: id(v) for k, v in vars(self_obj).items() if k not in ("scaling_factors", "horizon")},
        "fields": {k: tuple(v) for k, v in problem.fields.items()},
        "roles": {k: tuple(v) for k, v in problem.roles.items()},
        "extras": {k: id(v) for k, v in problem.extras.items()},
    }


def _tampering(before: dict, after: dict) -> str | None:
    if before["self"] != after["self"]:
        changed = sorted(set(before["self"].items()) ^ set(after["self"].items()))
        return f"guidance_fn changed self.{changed[0][0]} (only self.scaling_factors may change)"
    for key in ("fields", "roles", "extras"):
        if before[key] != after[key]:
            return f"guidance_fn modified self.problem.{key} in place"
    return None


def _classify(reason: str) -> str:
    r = reason.lower()
    if "modified its input" in r or "in place" in r:
        return "in-place"
    if " raised " in r:
        return "runtime"
    if "shape" in r or "torch.tensor" in r or "floating-point" in r:
        return "shape"
    if "non-finite" in r:
        return "non-finite"
    if "differentiable" in r or "does not depend" in r:
        return "differentiability"
    if "loading failed" in r:
        return "load"
    return "validation"


def run_job(job: dict) -> dict:
    from methods.guidance.user import GuideFileError, check_guidance_source, load_guide_source, _error_line

    src, filename = job["source"], job.get("filename", "guidance.py")
    t0 = time.perf_counter()

    def result(ok, stage, problems=(), checks=(), executed=True):
        return {"id": job.get("id"), "ok": ok, "stage": stage, "executed": executed,
                "problems": [{"line": p.line, "col": p.col, "reason": p.reason} if hasattr(p, "reason") else p
                             for p in problems],
                "checks": list(checks), "wall_s": round(time.perf_counter() - t0, 4)}

    problems = check_guidance_source(src, filename, pure=True)  # again: the parent checked, this is the sandbox
    if problems:
        return result(False, "static", problems, executed=False)
    try:
        guide = load_guide_source(src, filename)
    except GuideFileError as e:
        return result(False, "load", e.problems)
    problem, goal = _problem(job["task"])
    dyn = _dummy_dynamics(problem)
    checks = []
    for batch, horizon in job.get("shapes", [[3, 8], [2, 5]]):
        g = goal[None].expand(batch, -1).clone()
        gd, gv = problem.goal_inpaint(g)
        guide.bind(problem)  # a fresh self: empty scaling factors, as at the start of an episode
        before = _snapshot(guide.self_obj, problem)
        try:
            guide.validate(problem, horizon=horizon, batch=batch, dyn_model=dyn, grad_wrt="both",
                           calls=int(job.get("calls", 2)), goal=g, goal_normed_dims=[int(d) for d in gd],
                           goal_normed=gv.detach().clone())
        except GuideFileError as e:
            return result(False, _classify(e.reason), e.problems, checks)
        except Exception as e:  # noqa: BLE001 - e.g. autograd failing inside validate on a tampered graph
            return result(False, "runtime", [{"line": _error_line(e, filename), "col": 0,
                                              "reason": f"validation failed: {type(e).__name__}: {e}"}], checks)
        tampered = _tampering(before, _snapshot(guide.self_obj, problem))
        if tampered:
            return result(False, "in-place", [{"line": guide.def_line, "col": 0, "reason": tampered}], checks)
        checks.append(f"batch {batch} x horizon {horizon}, {int(job.get('calls', 2))} calls: shape ({batch},), "
                      "finite, d/d(states) non-zero and finite, d/d(actions) connected and finite, inputs and "
                      "self unchanged")
    # as the planner checks a guide file when it loads one (bench.run --guide): its default dummy goal is all
    # zeros, so normalisations of the goal need an epsilon
    guide.bind(problem)
    before = _snapshot(guide.self_obj, problem)
    try:
        guide.validate(problem, horizon=8, batch=3, dyn_model=dyn, grad_wrt="both", calls=int(job.get("calls", 2)))
    except GuideFileError as e:
        p0 = e.problems[0]
        return result(False, _classify(e.reason), [{"line": p0.line, "col": p0.col, "reason": (
            f"{p0.reason} (with the all-zero goal the planner uses when it loads a guide file)")}], checks)
    except Exception as e:  # noqa: BLE001
        return result(False, "runtime", [{"line": _error_line(e, filename), "col": 0,
                                          "reason": f"validation failed: {type(e).__name__}: {e}"}], checks)
    tampered = _tampering(before, _snapshot(guide.self_obj, problem))
    if tampered:
        return result(False, "in-place", [{"line": guide.def_line, "col": 0, "reason": tampered}], checks)
    checks.append("the planner's own load check (batch 3 x horizon 8, all-zero goal)")
    return result(True, "ok", (), checks)


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m bench.llm_guidance._worker")
    p.add_argument("--memory-mb", type=int, default=2048)
    a = p.parse_args()
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything the candidate prints goes to stderr, not into the protocol
    sys.stdout = sys.stderr
    import torch

    import bench.problem  # noqa: F401 - imports done before "ready"
    import methods.guidance.user  # noqa: F401

    torch.set_num_threads(1)
    note = _limit_memory(a.memory_mb)
    proto.write(json.dumps({"ready": True, "pid": os.getpid(), "memory": note}) + "\n")
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            job = json.loads(line)
            res = run_job(job)
        except Exception as e:  # noqa: BLE001 - never die on one bad job
            res = {"id": None, "ok": False, "stage": "crash", "executed": True, "checks": [], "wall_s": None,
                   "problems": [{"line": 0, "col": 0, "reason": f"validator error: {type(e).__name__}: {e}"}],
                   "trace": traceback.format_exc()[-2000:]}
        proto.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
