"""Per-method cost at a preset's model size: parameter counts, training throughput, batch-1 planning latency.

    python -m bench.perf.profile_methods --json results/benchmarks/methods_cpu.json [--methods M ...] [--tasks T ...]
        [--train-steps N] [--plan-reps N] [--preset paper] [--threads 2] [--device cpu]

Default cells: every registered method on door_open30, plus dexhanddiff on pen_half, hammer_half, relocate_half,
block_half. With ``--tasks``, every selected method runs on every given task.

Each cell builds the planner the way ``bench.run`` does (``registry.build_planner(method, planning_problem(task),
**preset.planner)`` after ``torch.manual_seed(preset.train.seed)``), with UNTRAINED weights (timing only):

* parameters: total, and of the denoiser alone (``planner.diffusion.model``, the temporal U-Net);
* training: a small synthetic ``EpisodeBatch`` (random-walk observations around the env's reset state, uniform
  actions in [-1, 1], the task's own goal vectors) -> ``fit_normalizers`` -> ``training_data`` -> the training
  loop's ``BatchSampler`` at the preset's batch size; one step = sample + ``planner.loss`` + backward + Adam step
  (as ``methods.training.train``; EMA, logging and checkpointing excluded); warm-up steps untimed, median of N;
* planning: ``planner.plan(obs, goal, history=obs[:, None], sampler, steps, horizon)`` at batch 1 on the env's
  reset observation and goal, with the task's plan horizon (``bench.evaluation.horizons_for``, capped at the
  training horizon); DDPM at 20 steps for every method, DPM-Solver++ at 10 steps for dexhanddiff; warm-up 1 call,
  median of N. ``plan_hz = 1000 / plan_ms``; ``control_hz_8 = 8 * 1000 / plan_ms`` is the control frequency if
  8 actions execute per plan, planning only: env stepping is EXCLUDED.

A failure of one cell (or one phase of it) is recorded in its entry (``error``) and the others go on.
Numbers depend on machine load: the 1-minute load average is recorded before and after.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

from bench.perf.common import fmt, median, text_table
from methods.provenance import load1, machine, write_record

DEFAULT_DOOR_TASK = "door_open30"
DEXHANDDIFF_EXTRA_TASKS = ("pen_half", "hammer_half", "relocate_half", "block_half")
EXEC_ACTIONS = 8  # actions executed per plan for the "control frequency" column


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.perf.profile_methods", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default="results/benchmarks/methods_cpu.json", help="output JSON path")
    p.add_argument("--methods", nargs="+", default=None, help="method ids (default: every registered method)")
    p.add_argument("--tasks", nargs="+", default=None,
                   help="task ids for every selected method (default: door_open30 for all, "
                        "plus pen/hammer/relocate/block _half for dexhanddiff)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--train-steps", type=int, default=5, help="timed training steps (median reported)")
    p.add_argument("--train-warmup", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=None, help="training batch (default: the preset's)")
    p.add_argument("--plan-reps", type=int, default=5, help="timed plan calls per sampler (median reported)")
    p.add_argument("--plan-warmup", type=int, default=1)
    p.add_argument("--ddpm-steps", type=int, default=20)
    p.add_argument("--dpm-steps", type=int, default=10)
    p.add_argument("--dpm-methods", nargs="*", default=["dexhanddiff"],
                   help="methods also timed with DPM-Solver++ (default: dexhanddiff)")
    p.add_argument("--episodes", type=int, default=20, help="synthetic training episodes")
    p.add_argument("--episode-len", type=int, default=100, help="actions per synthetic episode")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    return p


# ---------------------------------------------------------------------------------------------------------------


def other_processes(limit: int = 5) -> list[str]:
    """The busiest other processes (for judging contention); best effort."""
    try:
        out = subprocess.run(["ps", "-eo", "pid,pcpu,etime,args", "--sort=-pcpu"], capture_output=True, text=True,
                             timeout=10).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return []
    rows = []
    for line in out[1:]:
        parts = line.split(None, 3)
        if len(parts) < 4 or int(parts[0]) == os.getpid():
            continue
        try:
            if float(parts[1]) < 5.0:
                continue
        except ValueError:
            continue
        rows.append(line.strip()[:200])
        if len(rows) >= limit:
            break
    return rows


def _method_ids() -> list[str]:
    from methods import registry

    return [m.id for m in registry.list_methods()]


def default_cells(methods: list[str], tasks: list[str] | None) -> list[tuple[str, str]]:
    if tasks:
        return [(m, t) for t in tasks for m in methods]
    cells = [(m, DEFAULT_DOOR_TASK) for m in methods]
    if "dexhanddiff" in methods:
        cells += [("dexhanddiff", t) for t in DEXHANDDIFF_EXTRA_TASKS]
    return cells


# ---------------------------------------------------------------------------------------------------------------
def reset_state(task, seed: int = 0):
    """The env's reset observation (state vector) and goal vector, as float32 arrays."""
    import numpy as np

    env = task.make_env()
    try:
        o, info = env.reset(seed=seed)
        key = task.layout.obs_key
        s = np.asarray(o[key] if key is not None else o, dtype=np.float32)
        g = task.goal_vector(info["goal"]).astype(np.float32)
    finally:
        env.close()
    return s, g


def synthetic_episodes(task, problem, base_obs, n_episodes: int, length: int, seed: int):
    """Random but plausible episodes: observations random-walk from a perturbed reset state, actions uniform in
    [-1, 1], goals drawn from the task's goal space."""
    import numpy as np

    from methods.base import EpisodeBatch

    rng = np.random.default_rng(seed)
    S, A = problem.obs_dim, problem.action_dim
    obs, acts, goals = [], [], []
    for i in range(n_episodes):
        start = base_obs + rng.normal(0.0, 0.05, S)
        walk = np.cumsum(rng.normal(0.0, 0.01, (length + 1, S)), axis=0)
        obs.append((start + walk).astype(np.float32))
        acts.append(rng.uniform(-1.0, 1.0, (length, A)).astype(np.float32))
        goals.append(task.goal_vector(task.sample_goal_for_seed(seed * 1000 + i)).astype(np.float32))
    return EpisodeBatch(obs, acts, goals, dataset_id="synthetic", dataset_hash="none")


def count_params(module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


def profile_training(planner, data, batch_size: int, lr: float, warmup: int, steps: int, device, seed: int) -> dict:
    import torch

    from methods.training import BatchSampler

    t0 = time.perf_counter()
    planner.fit_normalizers(data)
    planner.to(device)
    train_data = planner.training_data(data, device)
    prep_s = time.perf_counter() - t0
    sampler = BatchSampler(train_data, batch_size, seed=seed)
    optimizer = torch.optim.Adam(planner.parameters(), lr=lr)
    planner.train()
    times, losses = [], []
    for i in range(warmup + steps):
        t = time.perf_counter()
        batch = sampler.sample()
        loss, _logs = planner.loss(batch)
        value = float(loss.detach())  # the loop checks finiteness before the update (a sync on CUDA)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t
        if i >= warmup:
            times.append(dt)
            losses.append(value)
    med = median(times)
    return {"batch_size": batch_size, "windows": len(train_data), "data_prep_s": prep_s, "warmup_steps": warmup,
            "timed_steps": steps, "step_s_all": times, "step_s_median": med,
            "step_s_min": min(times) if times else None,
            "steps_per_s": (1.0 / med) if med else None, "samples_per_s": (batch_size / med) if med else None,
            "loss_last": losses[-1] if losses else None,
            "loss_finite": all(v == v and abs(v) != float("inf") for v in losses)}


def profile_planning(planner, obs, goal, horizon: int, sampler: str, steps: int, warmup: int, reps: int,
                     device, seed: int) -> dict:
    import torch

    obs_t = torch.as_tensor(obs, device=device)[None]
    goal_t = torch.as_tensor(goal, device=device)[None]
    hist_t = obs_t[:, None]  # an episode's first plan: the history is the current observation
    planner.eval()
    if hasattr(planner, "reset"):
        planner.reset()
    times = []
    shape = None
    for i in range(warmup + reps):
        gen = torch.Generator(device=device).manual_seed(seed + i)
        t = time.perf_counter()
        plan = planner.plan(obs_t, goal_t, history=hist_t, sampler=sampler, steps=steps, generator=gen,
                            horizon=horizon)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = (time.perf_counter() - t) * 1000.0
        if i >= warmup:
            times.append(dt)
        shape = list(plan.actions.shape)
    med = median(times)
    return {"sampler": sampler, "steps": steps, "horizon": horizon, "batch": 1, "warmup": warmup, "reps": reps,
            "plan_ms_all": times, "plan_ms_median": med,
            "plan_ms_min": min(times) if times else None, "plan_hz": (1000.0 / med) if med else None,
            f"control_hz_{EXEC_ACTIONS}": (EXEC_ACTIONS * 1000.0 / med) if med else None,
            "actions_shape": shape}


def _err(e: BaseException) -> dict:
    return {"type": type(e).__name__, "message": str(e).splitlines()[0][:500] if str(e) else "",
            "traceback_tail": traceback.format_exc().strip().splitlines()[-6:]}


def profile_cell(method_id: str, task_id: str, preset, a, device) -> dict:
    import torch

    from bench.evaluation import horizons_for
    from bench.problem import planning_problem
    from bench.tasks import get_task
    from methods import registry
    from methods.accel import accelerate
    from methods.checkpoint import to_jsonable

    entry: dict = {"method": method_id, "task": task_id, "weights": "untrained (random init; timing only)",
                   "loadavg_1min_start": load1()}
    t_cell, cpu_cell = time.perf_counter(), time.process_time()
    try:
        task = get_task(task_id)
        problem = planning_problem(task)
        entry["resolved_method"] = registry.get_method(method_id).resolve(problem).id
        entry["problem"] = {"obs_dim": problem.obs_dim, "action_dim": problem.action_dim,
                            "goal_dim": problem.goal_dim, "cond_dim": problem.cond_dim}
        torch.manual_seed(preset.train.seed)
        planner = accelerate(registry.build_planner(method_id, problem, **dict(preset.planner)))
        entry["planner_config"] = to_jsonable(planner.config)
        diff = getattr(planner, "diffusion", None)
        denoiser = getattr(diff, "model", None)
        entry["params"] = {
            "total": count_params(planner),
            "denoiser": count_params(denoiser) if denoiser is not None else None,
            "denoiser_module": type(denoiser).__name__ if denoiser is not None else None,
            "by_child": {n: count_params(m) for n, m in planner.named_children() if count_params(m) > 0},
        }
        hz = horizons_for(task, train_horizon=getattr(planner.config, "horizon", None))
        entry["plan_horizon"], entry["replan_every"] = hz.plan_horizon, hz.replan_every
        obs, goal = reset_state(task, seed=0)
        data = synthetic_episodes(task, problem, obs, a.episodes, a.episode_len, a.seed)
        entry["synthetic_data"] = {"episodes": a.episodes, "actions_per_episode": a.episode_len}
    except Exception as e:  # noqa: BLE001 - recorded, the other cells go on
        entry["error"] = {"phase": "build", **_err(e)}
        entry["wall_s"] = time.perf_counter() - t_cell
        return entry

    batch = a.batch_size or preset.train.batch_size
    try:
        entry["train"] = profile_training(planner, data, batch, preset.train.lr, a.train_warmup, a.train_steps,
                                          device, a.seed)
    except Exception as e:  # noqa: BLE001
        entry.setdefault("errors", []).append({"phase": "train", **_err(e)})
    samplers = [("ddpm", a.ddpm_steps)]
    if method_id in (a.dpm_methods or []):
        samplers.append(("dpmsolver++", a.dpm_steps))
    entry["plan"] = {}
    for name, steps in samplers:
        key = f"{name}_{steps}"
        try:
            entry["plan"][key] = profile_planning(planner, obs, goal, hz.plan_horizon, name, steps,
                                                  a.plan_warmup, a.plan_reps, device, a.seed)
        except Exception as e:  # noqa: BLE001
            entry.setdefault("errors", []).append({"phase": f"plan:{key}", **_err(e)})
    if entry.get("errors"):
        entry["error"] = entry["errors"][0]
    entry["wall_s"] = time.perf_counter() - t_cell
    # process CPU seconds / wall seconds: about the thread count when the cores were ours, much less when shared
    entry["cpu_per_wall"] = (time.process_time() - cpu_cell) / entry["wall_s"] if entry["wall_s"] > 0 else None
    entry["loadavg_1min_end"] = load1()
    return entry


# ---------------------------------------------------------------------------------------------------------------
PROFILE_COLUMNS = [("method", "<18"), ("task", "<14"), ("params", ">9"), ("denoiser", ">9"), ("train it/s", ">10"),
                   ("H", ">3"), ("ddpm20 ms", ">10"), ("plan Hz", ">8"), ("ctl Hz(8)", ">9"), ("dpm10 ms", ">9"),
                   ("ctl Hz(8)", ">9"), ("cpu/wall", ">8")]


def format_table(results: list[dict]) -> str:
    rows = []
    for r in results:
        p, tr, plans = r.get("params", {}), r.get("train", {}), r.get("plan", {})
        dd = next((v for k, v in plans.items() if k.startswith("ddpm")), {})
        dpm = next((v for k, v in plans.items() if k.startswith("dpmsolver")), {})
        err = r.get("error")
        note = f"ERROR {err['phase']}: {err['type']}: {err['message'][:60]}" if err else ""
        rows.append([r["method"], r["task"], fmt(p.get("total"), ",d"), fmt(p.get("denoiser"), ",d"),
                     fmt(tr.get("steps_per_s"), ".3f"), fmt(r.get("plan_horizon"), "d"),
                     fmt(dd.get("plan_ms_median"), ".1f"), fmt(dd.get("plan_hz"), ".2f"),
                     fmt(dd.get(f"control_hz_{EXEC_ACTIONS}"), ".1f"), fmt(dpm.get("plan_ms_median"), ".1f"),
                     fmt(dpm.get(f"control_hz_{EXEC_ACTIONS}"), ".1f"), fmt(r.get("cpu_per_wall"), ".2f"), note])
    return text_table(PROFILE_COLUMNS, rows, footer=[
        f"(untrained weights; train it/s = loss + backward + Adam at the batch size above; plan at batch 1; "
        f"ctl Hz(8) = {EXEC_ACTIONS} * 1000 / plan_ms, env stepping excluded; "
        f"cpu/wall ~ threads when the cores were not shared)"])


def _record(a, argv_list, preset, device, load_before, procs_before, results, t0, *, cells: int,
            final: bool) -> dict:
    """The record (command line and commit added by ``write_record``)."""
    import torch

    return {
        "kind": "dexbench.perf.profile_methods",
        "format_version": 1,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "complete": final and len(results) == cells,
        "cells_planned": cells,
        "machine": machine(str(device)),
        "torch": {"version": torch.__version__, "num_threads": torch.get_num_threads(),
                  "num_threads_requested": a.threads},
        "load": {"loadavg_1min_before": load_before, "loadavg_1min_after": load1() if final else None,
                 "loadavg_1min_latest": load1(),
                 "busy_processes_before": procs_before, "busy_processes_after": other_processes() if final else None},
        "preset": preset.as_dict(),
        "settings": {"train_steps": a.train_steps, "train_warmup": a.train_warmup,
                     "batch_size": a.batch_size or preset.train.batch_size, "plan_reps": a.plan_reps,
                     "plan_warmup": a.plan_warmup, "ddpm_steps": a.ddpm_steps, "dpm_steps": a.dpm_steps,
                     "dpm_methods": a.dpm_methods, "episodes": a.episodes, "episode_len": a.episode_len,
                     "seed": a.seed, "exec_actions_per_plan": EXEC_ACTIONS},
        "notes": [
            "Untrained (randomly initialised) weights: the numbers are costs, not quality.",
            "train: one step = BatchSampler.sample + planner.loss + backward + Adam step (EMA/logging/checkpoints "
            "excluded), on windows from planner.training_data of a synthetic EpisodeBatch after fit_normalizers; "
            "median over timed steps after warm-up.",
            "plan: planner.plan at batch 1 on the env's reset observation and goal (seed 0), the task's plan "
            "horizon from bench.evaluation.horizons_for capped at the training horizon; median after warm-up.",
            f"control_hz_{EXEC_ACTIONS} = {EXEC_ACTIONS} * 1000 / plan_ms: the control frequency if "
            f"{EXEC_ACTIONS} actions execute per plan, planning only -- env stepping is EXCLUDED.",
            "The machine may be shared: see load (1-minute load average before and after, busy processes); "
            "medians of few reps under contention can be far from an idle machine's numbers; per cell, "
            "loadavg_1min_start/end and cpu_per_wall (process CPU s / wall s; ~threads when uncontended) say how "
            "shared the cores were, and step_s_min / plan_ms_min are the least contended repetitions.",
        ],
        "wall_s": time.perf_counter() - t0,
        "results": results,
    }


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0, 1 when some cell recorded an error (the JSON is written either way), 2 on bad arguments."""
    argv_list = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv_list)
    for name in ("train_steps", "plan_reps", "threads", "episodes", "episode_len", "ddpm_steps", "dpm_steps"):
        if getattr(a, name) <= 0:
            print(f"error: --{name.replace('_', '-')} must be positive", file=sys.stderr)
            return 2
    load_before = load1()
    procs_before = other_processes()

    import torch

    from bench.presets import get_preset

    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    preset = get_preset(a.preset)
    all_ids = _method_ids()
    methods = a.methods or all_ids
    unknown = [m for m in methods if m not in all_ids]
    if unknown:
        print(f"error: unknown method(s) {', '.join(unknown)}; valid: {', '.join(all_ids)}", file=sys.stderr)
        return 2
    cells = default_cells(methods, a.tasks)
    out = Path(a.json)

    t0 = time.perf_counter()
    results: list[dict] = []

    def write(final: bool) -> dict:
        rec = _record(a, argv_list, preset, device, load_before, procs_before, results, t0, cells=len(cells),
                      final=final)
        write_record(rec, out, module="bench.perf.profile_methods", argv=argv_list, device=str(device),
                     allow_nan=False)
        return rec

    write(False)  # rewritten after every cell: an interrupted run keeps what it measured
    for m, t in cells:
        print(f"[{time.perf_counter() - t0:6.1f} s] {m} on {t} ...", file=sys.stderr, flush=True)
        r = profile_cell(m, t, preset, a, device)
        if r.get("error"):
            print(f"    error ({r['error']['phase']}): {r['error']['type']}: {r['error']['message']}",
                  file=sys.stderr, flush=True)
        results.append(r)
        write(False)
    record = write(True)
    print(format_table(results))
    print(f"load avg 1 min: before {fmt(load_before, '.2f')}, after {fmt(record['load']['loadavg_1min_after'], '.2f')}"
          f"; torch threads {torch.get_num_threads()}; {record['wall_s']:.0f} s; json: {out}")
    return 1 if any(r.get("error") for r in results) else 0


def build_timing_planner(method: str, task, preset, device: str, **overrides):
    """The preset's planner (config ``overrides`` on top) with untrained weights and normalisers fitted on
    synthetic episodes."""
    import torch

    from bench.problem import planning_problem
    from methods import registry
    from methods.accel import accelerate

    problem = planning_problem(task)
    torch.manual_seed(preset.train.seed)
    planner = registry.build_planner(method, problem, **{**dict(preset.planner), **overrides})
    obs, _ = reset_state(task)
    planner.fit_normalizers(synthetic_episodes(task, problem, obs, 4, 40, 0))
    return accelerate(planner.to(device).eval())  # the harness's default speed layer


if __name__ == "__main__":
    sys.exit(main())
