"""Training throughput of the paper-size planners: the plain eager step against each speed option
(``methods.accel.train.SpeedOptions``) and the best combination, with a loss-equality check.

    python -m bench.perf.train_speed --json results/benchmarks/train_speed_cpu.json [--methods M ...] [--steps N]
        [--threads N] [--device cpu|cuda] [--variants V ...] [--warmup N] [--chunk N] [--profile]

What one measured step is: ``methods.training.TrainStep`` -- the object ``train()`` itself runs per step: batch
draw (``BatchSampler``), ``loss`` (compiled with ``compile``), the NaN guard (a host sync per step unless
``sync_every > 1``), ``zero_grad``, ``backward``, the Adam step, the EMA update (the preset's schedule) -- plus the
interval log accumulation; checkpoints and the once-per-``log_every`` metrics row are left out.

Protocol, per method (``registry.build_planner(method, planning_problem(task), **preset.planner)`` after
``torch.manual_seed(seed)``, ``fit_normalizers``, ``training_data`` on the device, batch 256 of the paper preset):

* every variant trains its own deep copy of the same initial planner, from the same seeds (the global RNG state is
  swapped in and out per variant), so all variants see the same batches, timesteps and noise;
* ``warmup`` untimed steps per variant first (the first one compiles: ``first_step_s``; ``compile_s`` = first step
  minus a steady step), then ``steps`` timed steps, *interleaved*: rounds of ``chunk`` steps of each variant in turn
  (order rotated per round), so a busy machine slows every variant alike; on CUDA the device is synchronised at
  chunk boundaries only (a per-step sync would hide what ``sync_every`` saves);
* ``steps_per_s`` = 1 / median per-step time over the chunks; ``speedup_vs_eager`` = eager's median / the variant's
  (same rounds); ``speedup_paired`` = median over rounds of the per-round ratio; ``cpu_s_per_step`` (process CPU
  time; less sensitive to other processes than wall time) and ``cpu_per_wall`` (about the thread count when the
  cores were ours, less when shared);
* losses: every step's loss against eager's at the same step -- ``loss_first_step_abs_diff``,
  ``loss_max_abs_diff``, ``loss_max_rel_diff``; ``loss_equal`` when the largest relative difference is at most
  ``LOSS_RTOL`` (the draws are the same; what remains is round-off that Adam's normalised steps amplify);
  ``param_rel_diff`` = ||w - w_eager|| / ||w_eager - w_init|| at the end (0: bit-identical weights), and
  ``param_rel_diff_effective`` the same without the biases a GroupNorm/BatchNorm cancels (``normalised_away``: their
  gradient is round-off, so their values are a random walk of +-lr steps that any other rounding changes);
* ``best``: the options of every variant faster than eager (paired speedup > ``BEST_MIN_SPEEDUP``, 1.02) with equal
  losses, merged
  (the faster of conflicting values), measured again in a second interleaved phase against eager (``phase`` 2).

``measure(methods, steps, threads, device)`` returns the records (``bench.perf.efficiency`` imports it); the CLI writes
them with machine, load and settings to ``--json`` (rewritten after every method). ``--profile`` adds a per-phase
breakdown of the eager step (sample / loss forward / NaN-check sync / backward / Adam / EMA / log accumulation; the
EMA is timed at every step there and reported amortised over ``ema_update_every``).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime as _dt
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.perf.common import fmt, text_table
from methods.provenance import cpu_name, load1, machine, write_record

DEFAULT_METHODS = ("dexhanddiff", "diffuser", "decision_diffuser", "diffusion_policy")
DEFAULT_TASK = "door_open90"
# name -> speed options (methods.accel.train.SpeedOptions); "best" is derived from the measured ones
VARIANTS: dict[str, dict[str, Any]] = {
    "eager": {},
    "adam_foreach": {"adam_impl": "foreach"},
    "adam_fused": {"adam_impl": "fused"},
    "sync_every": {"sync_every": 100},
    "time_major": {"unet_layout": "time_major"},
    "time_major_compile": {"unet_layout": "time_major", "compile": True},
    "compile": {"compile": True},
    "compile_max_autotune": {"compile": True, "compile_mode": "max-autotune-no-cudagraphs"},
    "compile_cudagraphs": {"compile": True, "compile_mode": "reduce-overhead"},  # CUDA only
    "all": {"adam_impl": "fused", "sync_every": 100, "compile": True},
}
DEFAULT_VARIANTS = ("eager", "adam_foreach", "adam_fused", "sync_every", "time_major", "compile", "time_major_compile")
LOSS_RTOL = 1e-3
BEST_MIN_SPEEDUP = 1.02  # an option joins "best" only when its paired speedup beats this (timing noise margin)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------------------------
def check_variants(names) -> list[str]:
    """Validated variant names (``eager`` first, added when missing); ``ValueError`` lists the valid ones."""
    names = list(names)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}; valid: {', '.join(VARIANTS)}")
    return ["eager"] + [n for n in dict.fromkeys(names) if n != "eager"]


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _get_rng(device):
    import torch

    return (torch.get_rng_state(), torch.cuda.get_rng_state(device) if device.type == "cuda" else None)


def _set_rng(state, device) -> None:
    import torch

    torch.set_rng_state(state[0])
    if state[1] is not None:
        torch.cuda.set_rng_state(state[1], device)


def training_set(task_id: str = DEFAULT_TASK, data: str = "auto", seed: int = 0):
    """``(problem, EpisodeBatch, description)``: 20 DAPG-regenerated door episodes when the DAPG policies are there
    (``data="dapg"``, or ``"auto"``), else 20 synthetic random-walk episodes (``"synthetic"``; timing does not
    depend on the values)."""
    import numpy as np

    from bench.problem import planning_problem
    from bench.tasks import get_task

    task = get_task(task_id)
    problem = planning_problem(task)
    if data not in ("auto", "dapg", "synthetic"):
        raise ValueError(f"data must be auto, dapg or synthetic, got {data!r}")
    dapg_dir = os.environ.get("HAND_DAPG_DIR", "/work/shared/data/hand_dapg")
    if data == "dapg" or (data == "auto" and Path(dapg_dir).is_dir() and task.train_data == "door"):
        try:
            import bench.data
            from data_collection.adroit import build_dapg

            root = tempfile.mkdtemp(prefix="train_speed_data_")
            build_dapg("door", episodes=20, seed=seed, root=root, dapg_dir=dapg_dir, workers=1, chunk_size=20,
                       progress=False)
            eps = bench.data.training_episodes(task_id, root=root)
            return problem, eps, f"dapg door, {len(eps.observations)} episodes ({dapg_dir})"
        except Exception as e:  # noqa: BLE001 - fall back to synthetic data
            if data == "dapg":
                raise
            _log(f"DAPG data unavailable ({type(e).__name__}: {e}); using synthetic episodes")
    from bench.perf.profile_methods import synthetic_episodes

    base = np.zeros(problem.obs_dim, np.float32)
    eps = synthetic_episodes(task, problem, base, 20, 200, seed)
    return problem, eps, "synthetic random-walk episodes (20 x 200 steps)"


def normalised_away(module) -> set[str]:
    """Names of the biases right before a GroupNorm/BatchNorm (the U-Net's conv blocks, the dynamics MLP): the
    normalisation cancels them, so their gradient is pure round-off, which Adam's normalised step turns into +-lr
    moves -- a random walk that any other rounding (another Adam kernel, a compiled kernel) changes without changing
    the model's function. ``param_rel_diff_effective`` leaves them out."""
    from torch import nn

    names = set()
    for prefix, m in module.named_modules():
        pre = f"{prefix}." if prefix else ""
        if hasattr(m, "conv") and isinstance(getattr(m, "norm", None), nn.GroupNorm):
            names.add(f"{pre}conv.bias")
        if isinstance(m, nn.Sequential):
            for i in range(len(m) - 1):
                if isinstance(m[i], nn.Linear) and isinstance(m[i + 1], nn.BatchNorm1d):
                    names.add(f"{pre}{i}.bias")
    return names


def flat_params(module, skip: set[str] = frozenset()):
    import torch

    return torch.cat([p.detach().float().reshape(-1).cpu() for n, p in module.named_parameters() if n not in skip])


class _Runner:
    """One variant: its own copy of the planner, optimiser, sampler, EMA, RNG state and timings."""

    def __init__(self, name: str, options: dict, template, train_data, base_config, device):
        import torch

        from methods.accel import train as fast_train
        from methods.backbone.ema import EMA
        from methods.training import BatchSampler, LogAccumulator, TrainStep

        self.name, self.options, self.device = name, dict(options), device
        self.config = cfg = base_config
        self.speed = speed = fast_train.with_speed_options(None, **options)
        self.module = copy.deepcopy(template)
        self.module.train()
        sampler = BatchSampler(train_data, cfg.batch_size, seed=cfg.seed, non_blocking=speed.sync_every > 1)
        optimizer = speed.optimizer(self.module.parameters(), cfg.lr)
        ema = EMA(self.module, decay=cfg.ema_decay, update_every=cfg.ema_update_every, start_step=cfg.ema_start_step)
        self.runner = TrainStep(self.module, sampler, optimizer, cfg, ema=ema, speed=speed)
        self.acc = LogAccumulator()
        torch.manual_seed(cfg.seed)  # as train() does for a fresh run
        self.rng = _get_rng(device)
        self.losses: list = []
        self.step_s: list[float] = []  # per-step time of each timed chunk
        self.cpu_s: list[float] = []
        self.wall_total = self.cpu_total = 0.0
        self.first_step_s: float | None = None
        self.warm_s: list[float] = []

    def run(self, n: int, timed: bool) -> None:
        _set_rng(self.rng, self.device)
        _sync(self.device)
        t0, c0 = time.perf_counter(), time.process_time()
        guard, log_every = self.runner.guard, self.config.log_every
        for _ in range(n):
            t_step = time.perf_counter()
            _loss, logs = self.runner.step()
            step = self.runner.step_count
            self.acc.add(logs)
            self.losses.append(logs["loss"])
            if guard.due(step) or step % log_every == 0:
                guard.check()
            if step % log_every == 0:
                self.acc.means()
                self.acc.reset()
            if not timed:
                _sync(self.device)
                dt = time.perf_counter() - t_step
                if self.first_step_s is None:
                    self.first_step_s = dt
                else:
                    self.warm_s.append(dt)
        _sync(self.device)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        self.rng = _get_rng(self.device)
        if timed:
            self.step_s.append(wall / n)
            self.cpu_s.append(cpu / n)
            self.wall_total += wall
            self.cpu_total += cpu

    def loss_values(self) -> list[float]:
        return [float(v) for v in self.losses]



def _run_phase(runners: list[_Runner], warmup: int, steps: int, chunk: int, label: str) -> None:
    for r in runners:
        t = time.perf_counter()
        r.run(warmup, timed=False)
        _log(f"    {label} warm-up {r.name}: {warmup} steps in {time.perf_counter() - t:.1f} s "
             f"(first {r.first_step_s:.2f} s)")
    rounds = max(1, math.ceil(steps / chunk))
    for k in range(rounds):
        n = min(chunk, steps - k * chunk) if steps > k * chunk else chunk
        order = runners[k % len(runners):] + runners[: k % len(runners)]
        for r in order:
            r.run(n, timed=True)


def _records(method: str, runners: list[_Runner], init_params, phase: int, common: dict) -> list[dict]:
    ref = runners[0]
    ref_losses = ref.loss_values()
    skip = normalised_away(ref.module)
    ref_params, ref_eff = flat_params(ref.module), flat_params(ref.module, skip)
    ref_update = float((ref_params - init_params[0]).norm())
    ref_update_eff = float((ref_eff - init_params[1]).norm())
    ref_med = statistics.median(ref.step_s)
    out = []
    for r in runners:
        med = statistics.median(r.step_s)
        losses = r.loss_values()
        diffs = [abs(a - b) for a, b in zip(losses, ref_losses)]
        rels = [d / max(abs(b), 1e-12) for d, b in zip(diffs, ref_losses)]
        params, eff = flat_params(r.module), flat_params(r.module, skip)
        steady = statistics.median(r.warm_s) if r.warm_s else med
        finite = all(math.isfinite(v) for v in losses)
        rec = {
            "method": method, "variant": r.name, "phase": phase, "options": r.options,
            "steps_per_s": 1.0 / med, "step_s_median": med, "step_s_min": min(r.step_s),
            "step_s_all": r.step_s,
            "speedup_vs_eager": ref_med / med,
            "speedup_paired": statistics.median(a / b for a, b in zip(ref.step_s, r.step_s)),
            "cpu_s_per_step": statistics.median(r.cpu_s),
            "speedup_cpu_time": statistics.median(ref.cpu_s) / statistics.median(r.cpu_s),
            "cpu_per_wall": r.cpu_total / r.wall_total if r.wall_total > 0 else None,
            "loss_first_step_abs_diff": diffs[0] if diffs else None,
            "loss_max_abs_diff": max(diffs) if diffs else None,
            "loss_max_rel_diff": max(rels) if rels else None,
            "loss_equal": bool(finite and rels and max(rels) <= LOSS_RTOL),
            "loss_bit_identical": losses == ref_losses,
            "param_rel_diff": float((params - ref_params).norm()) / max(ref_update, 1e-30),
            "param_rel_diff_effective": float((eff - ref_eff).norm()) / max(ref_update_eff, 1e-30),
            "param_max_abs_diff": float((params - ref_params).abs().max()),
            "losses": losses,
            "first_step_s": r.first_step_s,
            "compile_s": max(r.first_step_s - steady, 0.0) if r.speed.compile and r.first_step_s else None,
            "timed_steps": len(losses) - len(r.warm_s) - (1 if r.first_step_s is not None else 0),
            **common,
        }
        out.append(rec)
    return out


def best_options(records: list[dict]) -> dict[str, Any]:
    """Merged options of the variants faster than eager (paired speedup > ``BEST_MIN_SPEEDUP``) with equal losses;
    on a conflict the value of the faster variant wins."""
    good = [r for r in records if r["variant"] not in ("eager", "best") and r.get("loss_equal")
            and r.get("speedup_paired", 0.0) > BEST_MIN_SPEEDUP]
    merged: dict[str, Any] = {}
    for r in sorted(good, key=lambda r: r["speedup_paired"]):  # faster ones last: they win conflicts
        merged.update(r["options"])
    return merged


def _planner(method: str, problem, planner_kw: dict, seed: int):
    import torch

    from methods import registry

    torch.manual_seed(seed)
    return registry.build_planner(method, problem, **planner_kw)


def profile_step(planner, train_data, config, device, steps: int = 3, warmup: int = 1) -> dict:
    """Median milliseconds per phase of the eager step (synchronised between phases on CUDA)."""
    import torch

    from methods.backbone.ema import EMA
    from methods.training import BatchSampler, LogAccumulator

    module = copy.deepcopy(planner)
    module.train()
    sampler = BatchSampler(train_data, config.batch_size, seed=config.seed)
    optimizer = torch.optim.Adam(module.parameters(), lr=config.lr)
    ema = EMA(module, decay=config.ema_decay, update_every=1, start_step=0)
    acc = LogAccumulator()
    torch.manual_seed(config.seed)
    phases = ("sample", "loss_forward", "nan_check_sync", "backward", "adam", "ema_update", "log_accumulate")
    times: dict[str, list[float]] = {k: [] for k in phases}
    for i in range(warmup + steps):
        t = [time.perf_counter()]

        def mark():
            _sync(device)
            t.append(time.perf_counter())

        batch = sampler.sample()
        mark()
        loss, logs = module.loss(batch)
        mark()
        float(loss.detach())
        mark()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        mark()
        optimizer.step()
        mark()
        ema.update(i + 1)
        mark()
        acc.add({"loss": loss.detach(), **logs})
        mark()
        if i >= warmup:
            for k, a, b in zip(phases, t[:-1], t[1:]):
                times[k].append((b - a) * 1000.0)
    ms = {k: statistics.median(v) for k, v in times.items()}
    ms["ema_update_amortised"] = ms["ema_update"] / config.ema_update_every
    total = sum(v for k, v in ms.items() if k != "ema_update")  # the EMA counted amortised
    return {"ms": ms, "total_ms": total,
            "fraction": {k: v / total for k, v in ms.items() if k != "ema_update"},
            "steps": steps, "warmup": warmup, "ema_update_every": config.ema_update_every}


def measure(methods=DEFAULT_METHODS, steps: int = 10, threads: int = 1, device: str = "cpu", *,
            variants=DEFAULT_VARIANTS, warmup: int = 2, chunk: int = 2, task: str = DEFAULT_TASK,
            data: str = "auto", batch_size: int | None = None, preset: str = "paper",
            planner_overrides: dict | None = None, best: bool = True, seed: int = 0,
            profile: bool = False, on_method=None) -> list[dict]:
    """Records (one per method x variant, see the module docstring) of training steps/s at the preset's batch size
    on ``device`` with ``threads`` torch threads. ``on_method(method, records_so_far)`` is called after each
    method."""
    import torch

    from bench.presets import get_preset
    from methods import registry

    if steps < 1 or warmup < 1 or chunk < 1 or threads < 1:
        raise ValueError("steps, warmup, chunk and threads must be >= 1")
    names = check_variants(variants)
    known = [m.id for m in registry.list_methods()]
    bad = [m for m in methods if m not in known]
    if bad:
        raise ValueError(f"unknown method(s) {', '.join(bad)}; valid: {', '.join(known)}")
    dev = torch.device(device)
    pre = get_preset(preset)
    base_config = dataclasses.replace(pre.train, progress=False,
                                      **({"batch_size": batch_size} if batch_size else {}))
    planner_kw = {**dict(pre.planner), **(planner_overrides or {})}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        problem, eps, data_desc = training_set(task, data, seed)
        common = {"threads": torch.get_num_threads(), "device": str(dev),
                  "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_name(),
                  "torch_version": torch.__version__, "batch_size": base_config.batch_size, "task": task,
                  "data": data_desc, "planner": planner_kw, "warmup_steps": warmup, "chunk": chunk}
        records: list[dict] = []
        for method in methods:
            t_m = time.perf_counter()
            load0 = load1()
            _log(f"[train_speed] {method}: building ({planner_kw})")
            planner = _planner(method, problem, planner_kw, seed)
            planner.fit_normalizers(eps)
            planner.to(dev)
            train_data = planner.training_data(eps, dev)
            init = (flat_params(planner), flat_params(planner, normalised_away(planner)))
            params = int(init[0].numel())
            extra = {"params": params, "windows": len(train_data)}
            if profile:
                prof = profile_step(planner, train_data, base_config, dev)
                records.append({"method": method, "variant": "profile_eager", "phase": 0, **prof, **common, **extra})
                _log("    profile (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in prof["ms"].items()))
            runners = [_Runner(n, VARIANTS[n], planner, train_data, base_config, dev) for n in names]
            _run_phase(runners, warmup, steps, chunk, "phase 1")
            recs = _records(method, runners, init, 1, {**common, **extra})
            del runners
            records.extend(recs)
            if best:
                opts = best_options(recs)
                if opts:
                    _log(f"    best combination: {opts}")
                    runners = [_Runner("eager", {}, planner, train_data, base_config, dev),
                               _Runner("best", opts, planner, train_data, base_config, dev)]
                    _run_phase(runners, warmup, steps, chunk, "phase 2")
                    records.extend(_records(method, runners, init, 2, {**common, **extra}))
                    del runners
                else:
                    records.append({"method": method, "variant": "best", "phase": 2, "options": {},
                                    "note": "no option was faster than eager with equal losses: best = eager",
                                    **common, **extra})
            for r in records:
                if r["method"] == method:
                    r.setdefault("loadavg_1min_start", load0)
                    r.setdefault("loadavg_1min_end", load1())
                    r.setdefault("method_wall_s", time.perf_counter() - t_m)
            _log(format_table([r for r in records if r["method"] == method]))
            if on_method is not None:
                on_method(method, records)
        return records
    finally:
        torch.set_num_threads(threads_before)


# ---------------------------------------------------------------------------------------------------------------




TRAIN_COLUMNS = [("method", "<18"), ("variant", "<22"), ("ph", ">2"), ("steps/s", ">8"), ("speedup", ">7"),
                 ("paired", ">6"), ("cpu x", ">6"), ("cpu/wall", ">8"), ("loss max rel", ">12"), ("param rel", ">9"),
                 ("eff.", ">7"), ("compile s", ">9")]


def format_table(records: list[dict]) -> str:
    rows = [[r["method"], r["variant"], str(r.get("phase", 1)), fmt(r.get("steps_per_s"), ".3f"),
             fmt(r.get("speedup_vs_eager"), ".3f"), fmt(r.get("speedup_paired"), ".3f"),
             fmt(r.get("speedup_cpu_time"), ".3f"), fmt(r.get("cpu_per_wall"), ".2f"),
             fmt(r.get("loss_max_rel_diff"), ".2e"), fmt(r.get("param_rel_diff"), ".1e"),
             fmt(r.get("param_rel_diff_effective"), ".1e"), fmt(r.get("compile_s"), ".1f"), r.get("note") or ""]
            for r in records if not r["variant"].startswith("profile")]
    return text_table(TRAIN_COLUMNS, rows)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.perf.train_speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", required=True, help="output JSON path")
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    p.add_argument("--steps", type=int, default=10, help="timed steps per variant")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps per variant (the first compiles)")
    p.add_argument("--chunk", type=int, default=2, help="steps per variant per interleaved round")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), help=f"of: {', '.join(VARIANTS)}")
    p.add_argument("--no-best", action="store_true", help="skip the best-combination phase")
    p.add_argument("--profile", action="store_true", help="add a per-phase breakdown of the eager step")
    p.add_argument("--task", default=DEFAULT_TASK)
    p.add_argument("--data", default="auto", choices=("auto", "dapg", "synthetic"))
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's (paper: 256)")
    p.add_argument("--preset", default="paper")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv_list)
    try:
        check_variants(a.variants)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import torch

    from bench.perf.profile_methods import other_processes

    out = Path(a.json)
    t0 = time.perf_counter()
    header = {
        "kind": "dexbench.perf.train_speed", "format_version": 1,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(a.device),
        "load": {"loadavg_1min_before": load1(), "busy_processes_before": other_processes()},
        "settings": {"methods": a.methods, "variants": check_variants(a.variants), "steps": a.steps,
                     "warmup": a.warmup, "chunk": a.chunk, "threads": a.threads, "device": a.device,
                     "task": a.task, "data": a.data, "preset": a.preset, "batch_size": a.batch_size,
                     "best": not a.no_best, "loss_rtol": LOSS_RTOL, "variant_options": VARIANTS},
        "notes": [
            "one step = methods.training.TrainStep (batch draw, loss, NaN guard, zero_grad, backward, Adam, EMA) "
            "+ log accumulation; checkpoints and metrics rows excluded; see bench/perf/train_speed.py's docstring",
            "variants interleaved in rounds of --chunk steps so machine load hits all alike; wall-clock numbers "
            "on a shared machine still move: see cpu_per_wall, loadavg_1min_start/end and the process CPU time "
            "columns (cpu_s_per_step, speedup_cpu_time)",
            f"loss_equal: max relative loss difference to eager over all steps <= {LOSS_RTOL}",
        ],
    }

    def write(records, final: bool) -> None:
        rec = {**header, "complete": final, "wall_s": time.perf_counter() - t0, "records": records}
        if final:
            rec["load"] = {**header["load"], "loadavg_1min_after": load1(),
                           "busy_processes_after": other_processes()}
        write_record(rec, out, module="bench.perf.train_speed", argv=argv_list, device=a.device, allow_nan=False)

    write([], False)
    records = measure(a.methods, a.steps, a.threads, a.device, variants=a.variants, warmup=a.warmup,
                      chunk=a.chunk, task=a.task, data=a.data, batch_size=a.batch_size, preset=a.preset,
                      best=not a.no_best, seed=a.seed, profile=a.profile,
                      on_method=lambda m, recs: write(recs, False))
    write(records, True)
    print(format_table(records))
    print(f"torch {torch.__version__}, {a.threads} thread(s), device {a.device}; "
          f"load avg 1 min before {fmt(header['load']['loadavg_1min_before'], '.2f')}, after "
          f"{fmt(load1(), '.2f')}; {time.perf_counter() - t0:.0f} s; json: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
