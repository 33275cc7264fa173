"""Speed, measured side by side: control frequency per task, peers' planning latency, training throughput, data.

    python -m bench.perf.efficiency --json FILE [--methods dexhanddiff ...] [--tasks door_open90 ...]
        [--variants ddpm:20 dpmsolver++:10 ...] [--backends eager jit gemm] [--compile] [--episode-steps 64]
        [--repeats N] [--horizons protocol|paper|both] [--guide-backends graph eager]
        [--threads N] [--device cpu|cuda]
        [--peers] [--train] [--guide-cost] [--data-episodes N] [--skip-control]
        [--sweep-scaling DATA_ROOT [--sweep-preset P --sweep-methods M.. --sweep-tasks T.. --sweep-ckpt-dir D]]

Control frequency (the paper's efficiency table): the paper-size model (`paper` preset architecture, K = 20) with
UNTRAINED weights (timing does not depend on training; normalisers are fitted on short synthetic episodes around
the env's reset state, as `bench.perf.profile_methods` does), one environment (batch 1), full guidance (DexHandDiff:
composed guide with the dynamics model). Horizons (`--horizons`): `protocol` plans 32 and executes 8 on every task,
as the result tables do (`bench.evaluation.horizons_for`; `--door-horizon N` sets the door's plan = execute
horizon); `paper` uses the paper's efficiency-section setting (`PAPER_EFFICIENCY_HORIZONS`: the door executes 32
per plan, the block plans 8), the one its Hz figures were measured at; `both` adds those rows where they differ.
One untimed warm-up plan, then an episode of `--episode-steps` env steps through `bench.evaluation.run_batch`:
`control_hz` = executed actions / wall seconds (planning and env stepping included), `plan_ms` = median plan call.
Each variant runs once per denoiser backend (`--backends`, `methods.accel.denoiser`; `--repeats N`: N
episodes each, in rounds that visit every backend and variant once, the record giving the median and every
episode, since a shared machine's speed drifts from minute to minute): `eager` is the plain module (the
reference), `jit` the default traced graph (bitwise the same plans), `gemm` the named option that runs the U-Net
time-major, convolutions as matrix products (plans equal to float rounding; `bench.perf.conv_gemm`); `--compile` adds
`inductor` (torch.compile; compile time reported separately as `warmup_s`).

Peers (`--peers`, `bench.perf.peers`), training throughput (`--train`, `bench.perf.train_speed`), the guidance's share of a
plan and each term's cost (`--guide-cost`, `bench.perf.guide_cost`), expert-data generation
(`--data-episodes N`: N door episodes from the DAPG policy on all cores, and the share of a step spent in MuJoCo
itself: the floor no change outside the simulator can beat) and sweep scaling (`--sweep-scaling`: an
evaluation-only sweep with 1 worker vs all cores, of smoke models trained first, or with `--sweep-preset cpu` of
real cells whose models are already trained) are optional sections. The JSON has one record per (task, method,
horizon setting, sampler, steps, denoiser backend, guide backend: `--guide-backends graph eager`) with `control_hz`
and `plan_ms`, the sections' records, the paper's numbers and ratios, the machine and the versions. Numbers depend
on load: the 1-minute load average is recorded before and after.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench.perf.profile_methods import build_timing_planner  # noqa: F401 (part of this module's API)

from bench.perf.common import text_table
from bench.tasks import list_families
from methods.provenance import load1

# The paper's control frequencies (RTX 3090), declared by each family (`EnvFamily.paper_hz`)
PAPER_HZ = {f.name: f.paper_hz for f in list_families() if f.paper_hz is not None}
DEFAULT_TASKS = ("door_open90", "pen_full", "hammer_full", "relocate_full", "block_full")
# DPM-Solver++ 6, 4 and 3 steps matched K = 20's success on the trained door model (results/benchmarks/README.md)
DEFAULT_VARIANTS = ("ddpm:20", "dpmsolver++:10", "dpmsolver++:6", "dpmsolver++:4", "dpmsolver++:3")
# The paper's efficiency section times "receding horizon 8 for all tasks except Door (32 instead)" with the
# inference horizons of its implementation details (door and block plan 8, the others 32). Our result tables plan
# 32 and execute 8 everywhere (docs/protocol.md section 4), so only the door and the block differ: (plan, execute),
# declared by each family (`EnvFamily.paper_efficiency_horizons`).
PAPER_EFFICIENCY_HORIZONS = {f.name: f.paper_efficiency_horizons for f in list_families()
                             if f.paper_efficiency_horizons is not None}
HORIZON_SETTINGS = ("protocol", "paper", "both")




def _variants(specs) -> list[tuple[str, int]]:
    from bench.run import SAMPLERS

    out = []
    for s in specs:
        name, _, steps = s.partition(":")
        if name not in SAMPLERS or not steps.isdigit() or int(steps) <= 0:
            raise ValueError(f"bad variant {s!r}: use SAMPLER:STEPS with SAMPLER one of {', '.join(SAMPLERS)}")
        out.append((name, int(steps)))
    return out


def control_frequency(planner, task, *, sampler: str, steps: int, episode_steps: int, device: str,
                      door_horizon: int | None = None, seed: int = 0, setting: str = "protocol") -> dict:
    """One timed batch-1 episode. ``setting``: ``"protocol"`` plans and executes as the result tables do (the
    door's ``door_horizon``, if given, as both); ``"paper"`` as the paper's efficiency section
    (``PAPER_EFFICIENCY_HORIZONS``)."""
    import numpy as np
    import torch

    from bench.evaluation import EvalConfig, _call_plan, _state, horizons_for, run_batch
    from bench.problem import env_family

    fam = env_family(task)
    if setting not in ("protocol", "paper"):
        raise ValueError(f"horizon setting must be protocol or paper, got {setting!r}")
    ph = re = door_horizon if (fam == "door" and door_horizon) else None
    if setting == "paper" and fam in PAPER_EFFICIENCY_HORIZONS:
        ph, re = PAPER_EFFICIENCY_HORIZONS[fam]
    hz = horizons_for(task, train_horizon=getattr(planner.config, "horizon", None), plan_horizon=ph,
                      replan_every=re)
    cfg = EvalConfig(tries=1, seeds=1, sampler=sampler, steps=steps, plan_horizon=hz.plan_horizon,
                     replan_every=hz.replan_every, max_episode_steps=episode_steps, device=device, progress=False,
                     timing_episodes=0)
    env = task.make_env()
    o, info = env.reset(seed=seed)
    env.close()
    gen = torch.Generator(device=torch.device(device)).manual_seed(seed)
    obs_t = torch.as_tensor(_state(task, o)[None], device=device)
    goal_t = torch.as_tensor(task.goal_vector(info["goal"]).astype(np.float32)[None], device=device)
    t0 = time.perf_counter()
    _call_plan(planner, obs_t, goal_t, obs_t[:, None], cfg, gen)  # warm-up (and compilation), untimed
    warmup_s = time.perf_counter() - t0
    res = run_batch(planner, task, [seed], cfg, generator=gen)
    return {"task": task.id, "family": fam, "sampler": sampler, "steps": steps, "horizon_setting": setting,
            "plan_horizon": hz.plan_horizon,
            "replan_every": hz.replan_every, "env_steps": res.env_steps, "plans": res.plan_calls,
            "wall_s": res.wall_s, "control_hz": res.env_steps / res.wall_s, "plan_ms": statistics.median(res.plan_ms),
            "warmup_s": warmup_s, "paper_hz": PAPER_HZ.get(fam),
            "ratio_vs_paper": (res.env_steps / res.wall_s) / PAPER_HZ[fam] if fam in PAPER_HZ else None}


def _merge_repeats(runs: list[dict]) -> dict:
    """One record from the episodes of one cell: medians, with every episode's value kept (``*_all``)."""
    rec = dict(runs[0])
    hz = [r["control_hz"] for r in runs]
    rec.update(control_hz=statistics.median(hz), control_hz_all=hz, control_hz_min=min(hz), control_hz_max=max(hz),
               plan_ms=statistics.median(r["plan_ms"] for r in runs), plan_ms_all=[r["plan_ms"] for r in runs],
               wall_s=sum(r["wall_s"] for r in runs), warmup_s=runs[0]["warmup_s"], repeats=len(runs))
    if rec.get("paper_hz"):
        rec["ratio_vs_paper"] = rec["control_hz"] / rec["paper_hz"]
    return rec


def measure_control(methods, tasks, variants, *, episode_steps: int, device: str, backends=("eager", "jit", "gemm"),
                    door_horizon: int | None, repeats: int = 1, horizons: str = "protocol",
                    guide_backends=(None,), log=print) -> list[dict]:
    """One record per (task, method, horizon setting, backend, variant). With ``repeats`` > 1 each cell times that
    many episodes, in rounds that visit every backend and variant once, so a slow minute of a shared machine hits
    all of them alike; the record gives the medians and every episode's value. ``horizons``: ``"protocol"``,
    ``"paper"`` (the paper's efficiency-section horizons) or ``"both"`` (the paper's only where they differ).
    ``guide_backends``: how DexHandDiff evaluates its guide (``methods.accel.guide_graph``; None: the default), each
    timed like a denoiser backend."""
    from bench.presets import get_preset
    from bench.problem import env_family
    from bench.tasks import get_task
    from methods.accel import accelerate
    from methods.accel import backends as installed_backends

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if horizons not in HORIZON_SETTINGS:
        raise ValueError(f"horizons must be one of {', '.join(HORIZON_SETTINGS)}, got {horizons!r}")
    preset = get_preset("paper")
    out = []
    for task_id in tasks:
        task = get_task(task_id)
        differs = env_family(task) in PAPER_EFFICIENCY_HORIZONS
        settings = {"protocol": ["protocol"], "paper": ["paper"],
                    "both": ["protocol", "paper"] if differs else ["protocol"]}[horizons]
        cells = [(setting, sampler, steps) for setting in settings for sampler, steps in variants]
        for method in methods:
            planners = {}
            for backend in backends:
                for guide in guide_backends:
                    planner = build_timing_planner(method, task, preset, device)
                    accelerate(planner, denoiser=backend, guide=guide)
                    planners[backend, guide] = planner
            runs: dict[tuple, list[dict]] = {}
            errors: dict[tuple, str] = {}
            for _ in range(repeats):
                for (backend, guide), planner in planners.items():
                    for setting, sampler, steps in cells:
                        key = (backend, guide, setting, sampler, steps)
                        if key in errors:
                            continue
                        try:
                            rec = control_frequency(planner, task, sampler=sampler, steps=steps,
                                                    episode_steps=episode_steps, device=device,
                                                    door_horizon=door_horizon, setting=setting)
                        except Exception as e:  # noqa: BLE001  (one failing cell is recorded, the others go on)
                            errors[key] = f"{type(e).__name__}: {e}"
                            continue
                        runs.setdefault(key, []).append(rec)
            for setting, sampler, steps in cells:
                for (backend, guide), planner in planners.items():
                    key = (backend, guide, setting, sampler, steps)
                    guide_name = installed_backends(planner)["guide"]
                    tag = (f"{task_id} {method} {sampler}:{steps} {backend}"
                           + (f" guide {guide_name}" if len(guide_backends) > 1 else "")
                           + (" (paper horizons)" if setting == "paper" else ""))
                    if key in errors:
                        rec = {"task": task_id, "sampler": sampler, "steps": steps, "horizon_setting": setting,
                               "error": errors[key]}
                        log(f"{tag}: {rec['error']}")
                    else:
                        rec = _merge_repeats(runs[key])
                        spread = (f" (episodes {rec['control_hz_min']:.1f}-{rec['control_hz_max']:.1f})"
                                  if repeats > 1 else "")
                        log(f"{tag}: {rec['control_hz']:.1f} Hz{spread} (x{rec['ratio_vs_paper'] or 0:.1f} paper), "
                            f"plan {rec['plan_ms']:.1f} ms")
                    rec.update(method=method, backend=backend, guide_backend=guide_name,
                               compiled=backend == "inductor")
                    out.append(rec)
    return out


def measure_data(episodes: int, workers: int) -> dict:
    from data_collection import adroit

    root = Path(tempfile.mkdtemp(prefix="dexbench_eff_data_"))
    t0 = time.perf_counter()
    adroit.build_dapg("door", episodes=episodes, seed=0, root=root, workers=workers, progress=False)
    wall = time.perf_counter() - t0
    import shutil

    shutil.rmtree(root, ignore_errors=True)
    return {"episodes": episodes, "workers": workers, "wall_s": wall, "episodes_per_min": 60 * episodes / wall,
            "projected_5000_s": wall * 5000 / episodes, "goal_5000_s": 240.0,
            "physics": measure_physics_share(min(episodes, 10), workers)}


def measure_physics_share(episodes: int, cores: int) -> dict:
    """Expert rollouts in this process with `mujoco.mj_step` timed: how much of a step is the simulator itself.

    `physics_floor_5000_s` is what 5000 episodes cost on `cores` cores if everything but MuJoCo took no time: no
    change to our code can go below it without changing the simulation (and with it the data)."""
    import mujoco

    from data_collection.adroit_specs import adroit_spec
    from data_collection.dapg import load_policy
    from data_collection.rollout import make_env, rollout_episode

    spec, policy, env = adroit_spec("door"), load_policy("door"), make_env("door")
    rollout_episode(env, policy, spec, 0, False)  # warm-up
    inner, spent = mujoco.mj_step, [0.0]

    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - t

    mujoco.mj_step = timed  # gymnasium's MujocoEnv looks the function up on the module at every step
    try:
        t0 = time.perf_counter()
        for seed in range(1, episodes + 1):
            rollout_episode(env, policy, spec, seed, False)
        total = time.perf_counter() - t0
    finally:
        mujoco.mj_step = inner
        env.close()
    steps = episodes * spec.max_episode_steps
    steps_per_core_5000 = 5000 * spec.max_episode_steps / cores
    return {"episodes": episodes, "ms_per_step": 1e3 * total / steps, "mj_step_ms_per_step": 1e3 * spent[0] / steps,
            "physics_share": spent[0] / total, "cores": cores,
            "rollout_5000_s": steps_per_core_5000 * total / steps,
            "physics_floor_5000_s": steps_per_core_5000 * spent[0] / steps}


def measure_sweep_scaling(data_root, workers: int, *, tries: int = 3, seeds: int = 10,
                          episode_steps: int | None = 200, preset: str = "smoke",
                          methods=("diffuser", "dexhanddiff"), tasks=None, ckpt_dir=None,
                          data_source: str = "auto", train_models: bool | None = None) -> dict:
    """Evaluation-only sweep wall time, 1 worker vs ``workers`` (1 torch thread each), on table 1's cells of
    ``methods`` x ``tasks``. ``train_models`` (default: only for the ``smoke`` preset) trains the models once first,
    untimed, into a temporary folder: smoke models are small enough that each cell takes seconds. Otherwise the
    cells are real ones: the preset's models must already be trained in ``ckpt_dir`` (an error names the missing
    ones, so the benchmark never starts an hour of training), and ``episode_steps`` None keeps each task's own
    episode length, as a real sweep evaluates it."""
    from bench.sweep.executors import LocalExecutor
    from bench.presets import get_preset
    from bench.sweep.store import Store
    from bench.sweep import plan_sweep, restrict, run_sweep
    from bench.tables import get_table

    table = restrict(get_table("table1"), methods=set(methods), tasks=set(tasks) if tasks else None)
    if not table.entries:
        raise ValueError(f"no table1 cells for methods {sorted(methods)} and tasks {sorted(tasks or [])}")
    preset_obj = get_preset(preset).with_protocol(tries=tries, seeds=seeds, max_episode_steps=episode_steps)
    if train_models is None:
        train_models = preset == "smoke"
    tmp = Path(tempfile.mkdtemp(prefix="dexbench_eff_sweep_"))
    ck = tmp / "ckpt" if train_models else ckpt_dir
    if not train_models:
        from bench.evaluation.cell import default_ckpt_dir, is_trained

        plan = plan_sweep([table], preset_obj, data_source=data_source, data_root=data_root, device="cpu")
        missing = [k for k in plan.model_of if not is_trained(default_ckpt_dir(ck) / k, preset_obj.train.steps)]
        if missing:
            raise ValueError(f"sweep scaling on preset {preset!r} evaluates trained models; not trained in "
                             f"{default_ckpt_dir(ck)}: {', '.join(f'{k} ({plan.model_of[k][0]})' for k in missing)}")
        from bench.data import dataset_summary

        for task in {e.task for e in table.entries}:  # computed once per dataset ever, then read: not timed
            dataset_summary(task, data_source, data_root)

    def sweep(store: str, n: int):
        res = run_sweep([table], preset_obj, store=Store(tmp / store), executor=LocalExecutor(n), ckpt_dir=ck,
                        data_source=data_source, data_root=data_root, workers=n, progress=False, log=lambda m: None)
        if res["errors"]:
            raise RuntimeError(f"sweep failed: {res['errors'][0]}")
        return res

    if train_models:
        sweep("warm", 1)  # trains the models once, so both timed runs evaluate only
    times = {}
    for n in (1, workers):
        t0 = time.perf_counter()
        res = sweep(f"store{n}", n)
        times[n] = time.perf_counter() - t0
    return {"preset": preset, "data_source": data_source, "methods": sorted(methods),
            "tasks": sorted({e.task for e in table.entries}),
            "cells": res["cells"], "protocol": {"tries": tries, "seeds": seeds, "episode_steps": episode_steps},
            "wall_s_1_worker": times[1], f"wall_s_{workers}_workers": times[workers],
            "speedup": times[1] / times[workers], "goal_speedup": 1.8}


CONTROL_COLUMNS = [("task", "<15"), ("method", "<15"), ("plan/exec", "<10"), ("sampler:K", "<14"),
                   ("denoiser/guide", "<15"), ("plan ms", ">7"), ("control Hz", ">10"), ("paper Hz", ">8"),
                   ("x paper", ">7"), ("episodes (Hz)", "")]


def format_table(control: list[dict]) -> str:
    rows = []
    for r in control:
        if "error" in r:
            rows.append([r["task"], r["method"], "", f"{r['sampler']}:{r['steps']}", f"error: {r['error']}"])
            continue
        horizons = f"{r['plan_horizon']}/{r['replan_every']}" + ("*" if r.get("horizon_setting") == "paper" else "")
        backends = r.get("backend", "inductor" if r.get("compiled") else "eager") + (
            f"/{r['guide_backend']}" if r.get("guide_backend") else "")
        spread = f"{r['repeats']}: {r['control_hz_min']:.1f}-{r['control_hz_max']:.1f}" if r.get("repeats", 1) > 1 \
            else ""
        rows.append([r["task"], r["method"], horizons, f"{r['sampler']}:{r['steps']}", backends,
                     f"{r['plan_ms']:.1f}", f"{r['control_hz']:.1f}", f"{r['paper_hz'] or float('nan'):.2f}",
                     f"{r['ratio_vs_paper'] or float('nan'):.1f}", spread])
    footer = ["* the paper's efficiency-section horizons (door executes 32 per plan, block plans 8)"] \
        if any(r.get("horizon_setting") == "paper" for r in control) else []
    return text_table(CONTROL_COLUMNS, rows, rule=False, footer=footer)


def main(argv=None) -> int:
    from methods.accel.denoiser import BACKENDS
    from methods.accel.guide_graph import BACKENDS as GUIDE_BACKENDS

    p = argparse.ArgumentParser(prog="python -m bench.perf.efficiency", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default=None, help="write the records here")
    p.add_argument("--methods", nargs="+", default=["dexhanddiff"])
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), help="SAMPLER:STEPS")
    p.add_argument("--backends", nargs="+", default=["eager", "jit", "gemm"], choices=list(BACKENDS),
                   help="denoiser inference backends to time (methods.accel.denoiser)")
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd denoiser (= backend inductor)")
    p.add_argument("--guide-backends", nargs="+", default=[None], choices=list(GUIDE_BACKENDS),
                   help="how DexHandDiff evaluates its guide (methods.accel.guide_graph; default: "
                        "graph)")
    p.add_argument("--episode-steps", type=int, default=64)
    p.add_argument("--repeats", type=int, default=1,
                   help="timed episodes per control cell, in interleaved rounds over backends and variants "
                        "(the record keeps the median and every episode)")
    p.add_argument("--door-horizon", type=int, default=None,
                   help="the door's plan = replan horizon in the protocol rows (default: the result tables' 32/8)")
    p.add_argument("--horizons", default="protocol", choices=HORIZON_SETTINGS,
                   help="protocol: plan/execute as the result tables (32/8); paper: as the paper's efficiency "
                        "section (door 32/32, block 8/8, the others 32/8); both: add the paper's rows where they "
                        "differ")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--peers", action="store_true", help="diffusers ValueGuidedRLPipeline (and lerobot) latency")
    p.add_argument("--train", action="store_true", help="training throughput, eager vs fast paths")
    p.add_argument("--data-episodes", type=int, default=0, help="time N door expert episodes (0: skip)")
    p.add_argument("--skip-control", action="store_true",
                   help="leave out the control-frequency section (time only the optional sections asked for)")
    p.add_argument("--guide-cost", action="store_true",
                   help="DexHandDiff's guidance share of a plan and each guidance term's cost (bench.perf.guide_cost)")
    p.add_argument("--sweep-scaling", default=None, metavar="DATA_ROOT",
                   help="time an evaluation-only sweep with 1 vs all workers on the Adroit sets under DATA_ROOT")
    p.add_argument("--sweep-preset", default="smoke",
                   help="preset of the --sweep-scaling cells (smoke: tiny models trained first; any other: real "
                        "cells of models already trained in --sweep-ckpt-dir)")
    p.add_argument("--sweep-methods", nargs="+", default=["diffuser", "dexhanddiff"], help="table1 methods")
    p.add_argument("--sweep-tasks", nargs="+", default=None, help="table1 tasks (default: all six door goals)")
    p.add_argument("--sweep-tries", type=int, default=3)
    p.add_argument("--sweep-ckpt-dir", default=None, help="checkpoints of a non-smoke --sweep-preset")
    a = p.parse_args(argv)
    import torch

    from methods.provenance import git_commit, machine, versions
    from bench.tasks import UnknownTaskError, get_task

    try:
        if a.repeats < 1:
            raise ValueError(f"--repeats must be >= 1, got {a.repeats}")
        variants = _variants(a.variants)
        for t in a.tasks:
            get_task(t)
    except (ValueError, UnknownTaskError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.device == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda: no CUDA device is available", file=sys.stderr)
        return 2
    if a.threads:
        torch.set_num_threads(a.threads)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    t0, load0 = time.perf_counter(), load1()
    record = {"kind": "dexbench.perf.efficiency", "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(
        timespec="seconds"), "command_line": " ".join(["python", "-m", "bench.perf.efficiency", *(argv or sys.argv[1:])]),
        "machine": machine(a.device), "versions": versions(), "git": git_commit(), "load1_before": load0,
        "paper_hz": PAPER_HZ, "episode_steps": a.episode_steps}
    backends = list(dict.fromkeys(a.backends + (["inductor"] if a.compile else [])))
    record["control"] = [] if a.skip_control else measure_control(
        a.methods, a.tasks, variants, episode_steps=a.episode_steps, device=a.device, backends=backends,
        door_horizon=a.door_horizon, repeats=a.repeats, horizons=a.horizons,
        guide_backends=list(dict.fromkeys(a.guide_backends)), log=log)
    if a.peers:
        from bench.perf.peers import measure_peers

        record["peers"] = measure_peers(threads=torch.get_num_threads(), device=a.device)
    if a.train:
        from bench.perf.train_speed import measure

        record["training"] = measure(threads=torch.get_num_threads(), device=a.device)
    if a.guide_cost:
        from bench.perf.guide_cost import measure_guide_cost

        steps = next((k for name, k in variants if name == "ddpm"), 20)
        record["guide_cost"] = measure_guide_cost(a.tasks, steps=steps, device=a.device, log=log)
    if a.data_episodes:
        record["data"] = measure_data(a.data_episodes, os.cpu_count() or 1)
    if a.sweep_scaling:
        workers = os.cpu_count() or 1
        try:
            record["sweep_scaling"] = measure_sweep_scaling(
                a.sweep_scaling, workers, tries=a.sweep_tries, preset=a.sweep_preset,
                methods=a.sweep_methods, tasks=a.sweep_tasks, ckpt_dir=a.sweep_ckpt_dir,
                episode_steps=200 if a.sweep_preset == "smoke" else None)
        except (ValueError, KeyError) as e:
            print(f"error: --sweep-scaling: {e}", file=sys.stderr)
            return 2
        s = record["sweep_scaling"]
        print(f"sweep scaling ({s['preset']}, {s['cells']} cells): 1 worker {s['wall_s_1_worker']:.1f} s, "
              f"{workers} workers {s[f'wall_s_{workers}_workers']:.1f} s, "
              f"{s['speedup']:.2f}x (goal {s['goal_speedup']}x)")
    record["load1_after"], record["wall_s"] = load1(), time.perf_counter() - t0
    if record["control"]:
        print(format_table(record["control"]))
    if record.get("peers"):
        from bench.perf.peers import format_table as peers_table

        print(peers_table(record["peers"]))
    if record.get("training"):
        from bench.perf.train_speed import format_table as training_table

        print(training_table(record["training"]))
    if "data" in record:
        d, ph = record["data"], record["data"]["physics"]
        print(f"door expert data: {d['episodes']} episodes in {d['wall_s']:.1f} s on {d['workers']} workers, "
              f"projected 5000: {d['projected_5000_s']:.0f} s (goal {d['goal_5000_s']:.0f}); MuJoCo is "
              f"{100 * ph['physics_share']:.0f} % of a step, floor {ph['physics_floor_5000_s']:.0f} s")
    if a.json:
        from methods.provenance import write_record

        out = write_record(record, a.json, module="bench.perf.efficiency", argv=argv, device=a.device)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
