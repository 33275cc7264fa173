"""In-process A/B on the trained 3000-step DexHandDiff -disc. door model (unguided, goal inpainted): batch-1
plans of 64-step door_open90 episodes (K = 20, plan 32 / execute 8) with the jit denoiser, the time-major gemm
U-Net and the channels-first gemm layer rewrite, alternating round by round. Needs the cpu preset's checkpoint and
the door dataset (``make data-door-full``; the checkpoint trains on first use of ``bench.run`` with that model).

    python -m bench.perf.gemm_ab_trained [--rounds 4] [--method M] [--shipped] [--episode-steps 64] [--json FILE]
"""
import argparse
import time
from pathlib import Path


import torch

from bench.evaluation.cell import prepare
from bench.perf.efficiency import control_frequency
from methods.accel import accelerate
from methods.accel.denoiser import TracedDenoiser
from methods.accel.gemm_conv import gemm_copy
from methods.provenance import write_record

p = argparse.ArgumentParser()
p.add_argument("--rounds", type=int, default=4)
p.add_argument("--data-root", default=str(Path.home() / ".minari" / "datasets"))
p.add_argument("--ckpt-dir", default=str(Path.home() / ".cache" / "dexbench" / "checkpoints"))
p.add_argument("--json", default="results/benchmarks/gemm_unet_ab/trained_ab.json")
p.add_argument("--method", default="dexhanddiff_disc", help="a door method of the cpu preset")
p.add_argument("--shipped", action="store_true", help="the model shipped in results/cpu/models, not a local one")
p.add_argument("--episode-steps", type=int, default=64, help="control steps per timed episode")
a = p.parse_args()
torch.set_num_threads(1)
t0 = time.perf_counter()
prep = prepare(a.method, "door_open90", "cpu", data_source="auto", data_root=a.data_root, max_episodes=None,
               ckpt_dir=a.ckpt_dir, device="cpu", max_episode_steps=None, train=False, log=lambda m: None,
               planner_overrides=None, lazy_data=True, shipped_only=a.shipped)
prep.ensure_trained("cpu", False, lambda m: None)
planner, task = prep.planner.eval(), prep.task
accelerate(planner, denoiser="gemm")
diffusion = planner.diffusion
guide_wrapper = diffusion.__dict__["_guide_wrapper"]
backends = {"jit": TracedDenoiser(diffusion.model), "gemm": diffusion.__dict__["_fast_denoiser"],
            "gemm_layers": TracedDenoiser(diffusion.model, rewrite=gemm_copy, name="gemm_layers")}
runs = {k: [] for k in backends}
for _ in range(a.rounds):
    for name, backend in backends.items():
        diffusion.set_accelerators(backend, guide_wrapper)
        runs[name].append(control_frequency(planner, task, sampler="ddpm", steps=20, episode_steps=a.episode_steps,
                                            device="cpu"))
out = {name: {"plan_ms_all": [r["plan_ms"] for r in rs], "control_hz_all": [r["control_hz"] for r in rs]}
       for name, rs in runs.items()}
print({name: [round(v, 1) for v in rec["plan_ms_all"]] for name, rec in out.items()})
write_record({"threads": 1, "model": f"{a.method}, cpu preset (3000 steps), door_open90",
              "wall_s": time.perf_counter() - t0, "backends": out}, a.json, module="bench.perf.gemm_ab_trained")
