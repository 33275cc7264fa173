"""One prepared pass over every path a GPU user takes, with one throughput figure (`make gpu-smoke`).

    python -m bench.perf.gpu_smoke [--device cuda|cpu] [--out FILE] [--work DIR] [--only STEP,...]

Each step runs the real commands in-process (`bench.run`, `bench.sweep`) on the smoke preset and a 4-episode door
set built first, and is recorded as ok / failed (with its error's last line) / skipped (with why), with its wall
time:

* ``methods``: every planner trained and evaluated (``bench.run``, 1 try x 2 seeds);
* ``resume``: DexHandDiff trained 10 steps, then resumed to 20, against 20 uninterrupted steps (``bit_identical``),
  with the default numerics and with deterministic kernels (where it must be bit-identical);
* ``samplers``, ``denoisers``, ``guide_backends``: the trained DexHandDiff model planned every way;
* ``guide_file``: a guide file whose reward calls ``dyn_model`` (validated on the planner's device);
* ``shipped``: the committed cpu-preset door model evaluated on this device and on the CPU (same seeds);
* ``sweep_local``, ``sweep_ray``: a one-model smoke sweep on the local executor and on a local Ray cluster (GPUs per
  job on CUDA);
* ``throughput``: training steps/s of the paper preset's DexHandDiff door model, batch 256
  (``bench.perf.train_speed``, eager step).

On a machine without a GPU, ``--device cpu`` runs the same steps on the CPU (what can run without a GPU), which a
test does so the script cannot rot. The JSON goes to ``--out`` (default ``results/benchmarks/gpu_smoke_<device>.json``).
A step that fails does not stop the others; the exit code is 1 if any failed.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

from methods.provenance import REPO, git_commit, machine, versions, write_record

STEPS = ("methods", "resume", "samplers", "denoisers", "guide_backends", "guide_file", "shipped", "sweep_local",
         "sweep_ray", "throughput")
METHODS = ("dexhanddiff", "diffuser", "diffuser_inpaint", "decision_diffuser", "diffusion_policy", "bc")
DYN_GUIDE = (
    "import torch\n"
    "def guidance_fn(self, normed_obs, normed_actions, dyn_model=None, without_normalizer=False, **kwargs):\n"
    "    pred = dyn_model(normed_obs[:, :-1], normed_actions[:, :-1])\n"
    "    return -((pred - normed_obs[:, 1:]) ** 2).mean(dim=(1, 2))\n"
)


class Skip(Exception):
    """A step that cannot run here (said why)."""


class Smoke:
    def __init__(self, device: str, work: Path):
        self.device, self.work = device, work
        self.data_root = work / "data"
        self.ckpt = work / "ckpt"
        self.runs = work / "runs"

    # ---- helpers ---------------------------------------------------------------------------------------------
    def bench_run(self, *args: str, device: str | None = None, name: str = "run") -> dict:
        from bench import run as bench_run

        out = self.runs / f"{name}_{len(list(self.runs.glob('*'))) if self.runs.exists() else 0}"
        argv = [*args, "--data-root", str(self.data_root), "--ckpt-dir", str(self.ckpt), "--out", str(out),
                "--device", device or self.device, "--threads", "1"]
        if "--preset" not in args:
            argv += ["--preset", "smoke"]
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            rc = bench_run.main(argv)
        if rc != 0:
            lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
            raise RuntimeError(f"bench.run {' '.join(args)} exited {rc}: {lines[-1] if lines else ''}")
        (rec,) = [json.loads(p.read_text()) for p in out.glob("*.json")]
        return rec

    @staticmethod
    def brief(rec: dict) -> dict:
        s = rec["summary"]
        return {k: s.get(k) for k in ("success_mean", "ghost_l2", "plan_ms_mean", "control_hz") if k in s}

    # ---- steps -------------------------------------------------------------------------------------------------
    def data(self) -> dict:
        from data_collection import adroit

        if not (self.data_root / "dexbench/door/dapg-expert-v0/data/metadata.json").is_file():
            adroit.build_dapg("door", episodes=4, seed=0, root=self.data_root, workers=1, chunk_size=4,
                              progress=False)
        return {"root": str(self.data_root)}

    def methods(self) -> dict:
        return {m: self.brief(self.bench_run("--method", m, "--task", "door_open30", "--tries", "1", "--seeds", "2",
                                             name=m)) for m in METHODS}

    def resume(self) -> dict:
        """10 steps + resume to 20 against 20 uninterrupted, with the default numerics and with deterministic
        kernels (which must be bit-identical)."""
        from methods.numerics import Numerics

        out = {}
        try:
            for label, numerics in (("default", Numerics()), ("deterministic", Numerics(deterministic=True))):
                numerics.apply()
                out[label] = self._resume_once(label)
        finally:
            Numerics().apply()
        if not out["deterministic"]["bit_identical"]:
            raise RuntimeError(f"with deterministic kernels the resumed run differs by "
                               f"{out['deterministic']['max_abs_diff']:.3g}")
        return {**out["default"], "deterministic": out["deterministic"]}

    def _resume_once(self, label: str) -> dict:
        import torch

        from bench.evaluation.cell import prepare
        from bench.presets import get_preset
        from methods.checkpoint import latest_checkpoint, load_checkpoint

        preset = get_preset("smoke")
        dirs, resumed_from = {}, None
        for name, stages in (("split", (10, 20)), ("whole", (20,))):
            for steps in stages:
                prep = prepare("dexhanddiff", "door_open30", preset.with_train_steps(steps), data_source="dapg",
                               data_root=self.data_root, ckpt_dir=self.work / f"resume_{label}_{name}",
                               device=self.device, train=True)
                if name == "split" and steps == 20:
                    resumed_from = prep.train_info.get("resumed_from")
            dirs[name] = prep.run_dir
        a, b = (load_checkpoint(latest_checkpoint(dirs[n])).tensors for n in ("split", "whole"))
        same = all(torch.equal(a[k], b[k]) for k in a)
        worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a if a[k].is_floating_point())
        if resumed_from != 10:
            raise RuntimeError(f"the 20-step run did not resume from step 10 (resumed_from={resumed_from})")
        return {"bit_identical": same, "max_abs_diff": worst, "resumed_from": resumed_from}

    def samplers(self) -> dict:
        return {s: self.brief(self.bench_run("--method", "dexhanddiff", "--task", "door_open30", "--tries", "1",
                                             "--seeds", "2", "--sampler", s, name=f"sampler_{s}"))
                for s in ("ddpm", "ddim", "dpmsolver++")}

    def denoisers(self) -> dict:
        out = {}
        for d in ("eager", "jit", "gemm", "inductor"):
            if d == "gemm" and self.device == "cuda":
                out[d] = "skipped: a CPU-only backend"
                continue
            if d == "inductor" and self.device == "cpu":
                out[d] = "skipped on the CPU: compiling takes minutes on 2 cores (tests/methods/accel cover it)"
                continue
            out[d] = self.brief(self.bench_run("--method", "dexhanddiff", "--task", "door_open30", "--tries", "1",
                                               "--seeds", "2", "--denoiser", d, name=f"denoiser_{d}"))
        return out

    def guide_backends(self) -> dict:
        return {g: self.brief(self.bench_run("--method", "dexhanddiff", "--task", "door_open30", "--tries", "1",
                                             "--seeds", "2", "--guide-backend", g, name=f"guide_{g}"))
                for g in ("graph", "eager")}

    def guide_file(self) -> dict:
        f = self.work / "dyn_guide.py"
        f.write_text(DYN_GUIDE)
        rec = self.bench_run("--method", "dexhanddiff", "--task", "door_open30", "--tries", "1", "--seeds", "2",
                             "--guide", str(f), name="guide_file")
        return {**self.brief(rec), "guide_sha256": rec["guide_file"]["sha256"]}

    def shipped(self) -> dict:
        args = ("--method", "dexhanddiff", "--task", "door_open90", "--preset", "cpu", "--shipped", "--tries", "1",
                "--seeds", "2", "--max-episode-steps", "24")
        here = self.bench_run(*args, name="shipped_here")
        cpu = self.bench_run(*args, device="cpu", name="shipped_cpu") if self.device != "cpu" else here
        first = lambda r: [e.get("final_goal_quantity") for e in r["episodes"]]  # noqa: E731
        return {"device": self.brief(here), "cpu": self.brief(cpu), "final_goal_quantity": {
            "device": first(here), "cpu": first(cpu)}}

    def _sweep(self, *extra: str) -> dict:
        from bench.sweep import main as sweep_main

        store = self.work / f"store_{len(extra)}"
        argv = ["table1", "--preset", "smoke", "--methods", "diffuser", "--tasks", "door_open30", "--quiet",
                "--no-render", "--threads", "1", "--data-root", str(self.data_root), "--ckpt-dir", str(self.ckpt),
                "--store", str(store), "--out", str(self.work / "tables"), "--device", self.device, *extra]
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            rc = sweep_main(argv)
        if rc != 0:
            lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
            raise RuntimeError(f"bench.sweep exited {rc}: {lines[-1] if lines else ''}")
        cells = [json.loads(p.read_text()) for p in store.rglob("*.json") if p.name != "index.json"]
        cells = [c for c in cells if c.get("kind") == "dexbench.cell"]
        return {"cells": len(cells), "devices": sorted({c["eval_config"]["device"] for c in cells}),
                "numerics": cells[0].get("numerics") if cells else None}

    def sweep_local(self) -> dict:
        return self._sweep("--workers", "1")

    def sweep_ray(self) -> dict:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise Skip("Ray is not installed (pip install -e '.[ray]')") from None
        return self._sweep("--executor", "ray", "--workers", "1",
                           *(["--gpus-per-job", "1"] if self.device == "cuda" else []))

    def throughput(self) -> dict:
        from bench.perf.train_speed import measure

        steps = 20 if self.device == "cuda" else 2
        (rec,) = measure(["dexhanddiff"], steps=steps, threads=1, device=self.device, variants=("eager",),
                         warmup=2 if self.device == "cuda" else 1, chunk=1, best=False, data="synthetic")
        keep = ("steps_per_s", "cpu_s_per_step", "first_step_s", "params", "device_name", "batch_size", "planner")
        return {k: rec.get(k) for k in keep if k in rec} | {"timed_steps": steps,
                                                             "paper_5e5_steps_hours": 5e5 / rec["steps_per_s"] / 3600}


def run(device: str, work: Path, only: list[str] | None = None, log=print) -> dict:
    smoke = Smoke(device, work)
    steps: list[dict] = []
    t_all = time.perf_counter()
    for name in ("data", *STEPS):
        if only and name != "data" and name not in only:
            continue
        t0 = time.perf_counter()
        try:
            detail = getattr(smoke, name)()
            status = "ok"
        except Skip as e:
            detail, status = str(e), "skipped"
        except Exception as e:  # noqa: BLE001 - a smoke check reports every failure, then goes on
            detail = traceback.format_exception_only(type(e), e)[-1].strip()
            status = "failed"
        steps.append({"step": name, "status": status, "wall_s": round(time.perf_counter() - t0, 2),
                      "detail": detail})
        log(f"[gpu_smoke] {name}: {status} ({steps[-1]['wall_s']:.1f} s)"
            + ("" if status == "ok" else f": {detail}"))
        if name == "data" and status != "ok":
            break
    from methods.numerics import current

    return {"kind": "dexbench.gpu_smoke", "format_version": 1, "device": device,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "wall_s": time.perf_counter() - t_all,
            "ok": all(s["status"] != "failed" for s in steps), "steps": steps, "numerics": current(),
            "git": git_commit(), "machine": machine(device), "versions": versions(),
            "command_line": " ".join(["python", "-m", "bench.perf.gpu_smoke", *sys.argv[1:]])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.perf.gpu_smoke", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when torch sees a GPU)")
    p.add_argument("--out", default=None)
    p.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    p.add_argument("--only", default=None, help=f"comma-separated steps of {', '.join(STEPS)}")
    a = p.parse_args(argv)
    import torch

    device = a.device or ("cuda" if torch.cuda.is_available() else "cpu")
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # before cuBLAS starts: the deterministic resume
    if device == "cuda" and not torch.cuda.is_available():
        from bench.sweep.placement import cuda_status

        print(f"error: --device cuda: {cuda_status()[1]}", file=sys.stderr)
        return 2
    only = a.only.split(",") if a.only else None
    bad = [s for s in only or () if s not in STEPS]
    if bad:
        print(f"error: unknown step(s) {', '.join(bad)}; valid: {', '.join(STEPS)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="gpu_smoke_") as tmp:
        rec = run(device, Path(a.work) if a.work else Path(tmp), only)
    out = Path(a.out) if a.out else REPO / "results" / "benchmarks" / f"gpu_smoke_{device}.json"
    write_record(rec, out, module="bench.perf.gpu_smoke", argv=argv, device=device)
    print(f"[gpu_smoke] {'all steps ran' if rec['ok'] else 'FAILED steps'}; record: {out}")
    return 0 if rec["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
