"""In-process A/B of the gemm backend's two U-Net paths on whole guided plans: the frozen time-major TimeMajorUnet
(``gemm``, now the backend for TemporalUnet) against the channels-first layer rewrite it replaced (``gemm_layers``,
``gemm_copy``), with ``jit`` as the reference, episodes alternating round by round in one process (this VM's speed
drifts too much between processes to compare runs).

    python -m bench.perf.gemm_ab [--rounds 5] [--tasks door_open90 ...] [--episode-steps 64] [--json FILE]
"""
import argparse
import statistics
import time


import torch

from bench.perf.efficiency import build_timing_planner, control_frequency
from bench.presets import get_preset
from bench.tasks import get_task
from methods.accel import accelerate
from methods.accel.denoiser import TracedDenoiser
from methods.accel.gemm_conv import gemm_copy
from methods.provenance import write_record

p = argparse.ArgumentParser()
p.add_argument("--rounds", type=int, default=5)
p.add_argument("--json", default="results/benchmarks/gemm_unet_ab/ab.json")
p.add_argument("--tasks", nargs="+", default=["door_open90", "pen_full", "hammer_full", "relocate_full", "block_full"])
p.add_argument("--episode-steps", type=int, default=64, help="control steps per timed episode")
a = p.parse_args()
torch.set_num_threads(1)
cells = [(t, "protocol") for t in a.tasks]
if "block_full" in a.tasks:
    cells.append(("block_full", "paper"))
t0 = time.perf_counter()
out = []
for task_id, setting in cells:
    task = get_task(task_id)
    planners = {}
    for name in ("jit", "gemm", "gemm_layers"):
        planner = build_timing_planner("dexhanddiff", task, get_preset("paper"), "cpu")
        accelerate(planner, denoiser="gemm" if name == "gemm_layers" else name)
        if name == "gemm_layers":  # the old channels-first rewrite, installed beside the same guide
            d = planner.diffusion
            d.set_accelerators(TracedDenoiser(d.model, rewrite=gemm_copy, name="gemm_layers"),
                               d.__dict__["_guide_wrapper"])
        planners[name] = planner
    runs = {k: [] for k in planners}
    for _ in range(a.rounds):
        for name, planner in planners.items():
            runs[name].append(control_frequency(planner, task, sampler="ddpm", steps=20, episode_steps=a.episode_steps,
                                                device="cpu", setting=setting))
    rec = {"task": task_id, "setting": setting, "plan_horizon": runs["jit"][0]["plan_horizon"],
           "replan_every": runs["jit"][0]["replan_every"]}
    for name, rs in runs.items():
        rec[name] = {"plan_ms": statistics.median(r["plan_ms"] for r in rs), "plan_ms_all": [r["plan_ms"] for r in rs],
                     "control_hz": statistics.median(r["control_hz"] for r in rs),
                     "control_hz_all": [r["control_hz"] for r in rs]}
    rec["gemm_over_gemm_layers_plan_ms"] = rec["gemm"]["plan_ms"] / rec["gemm_layers"]["plan_ms"]
    print(f"{task_id} {setting}: plan ms jit {rec['jit']['plan_ms']:.1f}, "
          f"gemm_layers {rec['gemm_layers']['plan_ms']:.1f}, gemm {rec['gemm']['plan_ms']:.1f} "
          f"(x{rec['gemm_over_gemm_layers_plan_ms']:.3f}); Hz "
          f"{rec['jit']['control_hz']:.1f} / {rec['gemm_layers']['control_hz']:.1f} / {rec['gemm']['control_hz']:.1f}",
          flush=True)
    out.append(rec)
write_record({"threads": 1, "rounds": a.rounds,
              "method": "dexhanddiff (untrained, paper size, full guidance, graph guide)", "sampler": "ddpm:20",
              "wall_s": time.perf_counter() - t0, "cells": out}, a.json, module="bench.perf.gemm_ab")
