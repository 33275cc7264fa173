"""One benchmark cell: data -> trained (or reused) planner -> receding-horizon evaluation -> result record.

    python -m bench.run --method M --task T [--preset smoke|quick|paper] [--tries N] [--seeds N]
        [--sampler ddpm|ddim|dpmsolver++] [--steps K] [--guide FILE] [--data-source auto|dapg|minari]
        [--data-root DIR] [--ckpt-dir DIR] [--out DIR] [--json] [--device cpu|cuda] [--retrain]
        [--plan-horizon H] [--replan-every N] [--max-episode-steps N] [--split test|tune|train_side]

Checkpoints: `<ckpt-dir>/<CheckpointMeta.key()>/` (default `$DEXBENCH_HOME/checkpoints`, else
`~/.cache/dexbench/checkpoints`); the key covers method id + config, dataset id + hash and preset (name + training
config minus resumable fields), so the same method, data and preset reuse the trained model, and an interrupted
training run resumes from its last checkpoint. `TRAINED.json` in that folder marks a finished training run.
Result records go to `--out` (default `$DEXBENCH_HOME/runs`, else `~/.cache/dexbench/runs`): outside the repo;
results worth committing are copied deliberately.

User errors print one line (`error: ...`) and exit 2.

As a library (a notebook), the command line's two halves: the names resolved once into a frozen run
(`bench.evaluation.run_spec.resolve_run`), then `run(spec, RunOptions(...)) -> record` (docs/planners.md).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from methods.provenance import dexbench_home, git_commit, machine, versions  # noqa: F401 (re-exported)

if TYPE_CHECKING:
    from bench.evaluation.run_spec import RunSpec

SAMPLERS = ("ddpm", "ddim", "dpmsolver++")
DATA_SOURCES = ("auto", "dapg", "minari")
DEVICES = ("cpu", "cuda")
CPU_ONLY_SPEED = ("gemm", "time_major")  # --denoiser gemm, --unet-layout time_major: faster on a CPU only
SPLITS = ("test", "tune", "train_side")  # bench.evaluation.EVAL_SEED_BASE's keys, without importing torch to check


class UserError(Exception):
    """A mistake in the command line or a missing input: printed as one line, no traceback."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m bench.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--method", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--preset", default="smoke")
    p.add_argument("--tries", type=int, default=None)
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--sampler", default=None, help=f"one of {', '.join(SAMPLERS)} (default ddpm)")
    p.add_argument("--steps", type=int, default=None, help="denoising steps at inference (default: the model's K)")
    p.add_argument("--guide", default=None, help="guidance spec file (methods that take one)")
    p.add_argument("--data-source", default="auto", help=f"one of {', '.join(DATA_SOURCES)}, or local:DATASET_ID (a "
                                                          "named data arm: that local set of the task's env)")
    p.add_argument("--data-root", default=None, help="Minari datasets root (default $MINARI_DATASETS_PATH)")
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--train-steps", type=int, default=None,
                   help="train the preset's model to this many steps instead of the preset's (the same model: it "
                        "resumes from its checkpoint; the checkpoint a finished run ended at is kept, so results "
                        "of the preset's own step count stay reproducible). For training-budget studies")
    p.add_argument("--out", default=None)
    p.add_argument("--json", action="store_true", help="print the result record as JSON on stdout")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; use 1 when other jobs share the cores: "
                        "2 threads competing with another busy process ran ~20x slower here)")
    p.add_argument("--denoiser", default=None, choices=["eager", "jit", "gemm", "inductor"],
                   help="how planning runs the denoiser (default jit: a traced graph, bitwise the same plans as "
                        "eager; gemm: jit of the U-Net run time-major, convolutions as matrix products, equal to "
                        "float rounding, 1.5x jit's forward at batch 1 and 1.4-3.2x at batch 10 on an AMD EPYC "
                        "(results/benchmarks/README.md); inductor: torch.compile, float-tolerance "
                        "equal, compiles per shape)")
    p.add_argument("--compile", action="store_true", help="same as --denoiser inductor")
    p.add_argument("--guide-backend", default=None, choices=["graph", "eager"],
                   help="how DexHandDiff plans evaluate its composed guide (default graph: its "
                        "reward and gradient as one captured graph, bitwise the same plans as eager autograd on the "
                        "CPU and 2-3x faster per guide step; methods/guidance/graph.py)")
    p.add_argument("--unet-layout", default=None, choices=["channels_first", "time_major"],
                   help="how training runs the U-Net (a speed option: same model key). Default "
                        "channels_first; time_major: the deep convolutions as matrix "
                        "products, 1.45-1.9x the training steps/s on a 2-core CPU, losses equal to float round-off")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="a sampling-time planner setting, e.g. guidance_scale=2000 (JSON values; repeatable). Only "
                        "fields that leave the trained model unchanged are allowed, so the checkpoint is reused")
    p.add_argument("--retrain", action="store_true", help="discard a cached model and train from scratch")
    p.add_argument("--shipped", action="store_true",
                   help="evaluate the model of this method, config and preset committed under results/<preset>/models "
                        "(bench.shipped) whatever training data this machine has; an error if there is none")
    p.add_argument("--plan-horizon", type=int, default=None)
    p.add_argument("--replan-every", type=int, default=None)
    p.add_argument("--max-episode-steps", type=int, default=None)
    p.add_argument("--split", default="test",
                   help="test (reported goals), tune (held-out tuning goals) or train_side (goals from the training "
                        "side of a half-side task: the in-distribution control, never reported)")
    p.add_argument("--max-episodes", type=int, default=None, help="train on at most N episodes")
    p.add_argument("--tf32", action="store_true", help="CUDA: allow TF32 matrix products and convolutions "
                   "(default off: fp32, CPU-equal to tolerance; methods.numerics)")
    p.add_argument("--deterministic", action="store_true",
                   help="CUDA: deterministic algorithms only (bit-identical reruns on one device; slower)")
    return p


@dataclass(frozen=True)
class RunOptions:
    """Where a run's data, models and record live, and what of the preset's protocol it overrides (None: the
    preset's). `guide`: a guidance file (a sampling-time choice of the DexHandDiff family: same model).
    `command_line`: what the record says made it (the CLI's own; a library call is named as one). `log`: where
    progress lines go (default stderr)."""

    tries: int | None = None
    seeds: int | None = None
    sampler: str | None = None
    steps: int | None = None
    plan_horizon: int | None = None
    replan_every: int | None = None
    split: str = "test"
    device: str = "cpu"
    data_source: str = "auto"
    data_root: str | None = None
    ckpt_dir: str | None = None
    max_episodes: int | None = None
    retrain: bool = False
    shipped: bool = False
    guide: str | None = None
    out: str | None = None
    command_line: str | None = None
    log: Callable[[str], None] | None = None


def _as_tuple(v):
    return tuple(_as_tuple(x) for x in v) if isinstance(v, list) else v


def sampling_overrides(items: list[str], method: str, entry, problem) -> dict:
    """``FIELD=VALUE`` strings -> config overrides of the resolved method `entry`, checked against its sampling-only
    fields (anything that changes the trained model is refused)."""
    import dataclasses

    if not items:
        return {}
    base = entry.make_config()
    cfg_cls = type(base)
    allowed = tuple(getattr(cfg_cls, "SAMPLING_FIELDS", ()))
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--set {item!r}: expected FIELD=VALUE")
        if name not in allowed:
            what = "changes the trained model" if name in fields else f"is not a setting of {method}"
            raise UserError(f"--set {name}: {what}; sampling-time settings of {method}: "
                            f"{', '.join(allowed) or 'none'}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw  # a bare string, e.g. guide=goal
        out[name] = _as_tuple(value)
    try:
        cfg = entry.make_config(**out)
    except (TypeError, ValueError) as e:
        raise UserError(f"--set: {e}") from None
    if cfg.training_identity() != base.training_identity():  # e.g. a guide choice the training depends on
        raise UserError(f"--set {', '.join(out)}: changes the trained model of {method} (its checkpoint identity); "
                        "use a registered variant instead")
    return out


def parse_overrides(items: list[str], method: str, task_id: str) -> dict:
    """`sampling_overrides` from a method and a task name, for the diagnostics' command lines (their own edge)."""
    from bench.problem import planning_problem
    from bench.tasks import get_task
    from methods import registry

    if not items:
        return {}
    problem = planning_problem(get_task(task_id))
    return sampling_overrides(items, method, registry.get_method(method).resolve(problem), problem)


def _check_flags(a) -> None:
    """The checks of the command line that need no name resolved."""
    if a.train_steps is not None and a.train_steps <= 0:
        raise UserError(f"--train-steps must be positive (got {a.train_steps})")
    if a.sampler is not None and a.sampler not in SAMPLERS:
        raise UserError(f"unknown sampler {a.sampler!r}; valid samplers: {', '.join(SAMPLERS)}")
    from bench.data import is_data_source

    if not is_data_source(a.data_source):
        raise UserError(f"unknown data source {a.data_source!r}; valid: {', '.join(DATA_SOURCES)}, local:DATASET_ID")
    if a.device not in DEVICES:
        raise UserError(f"unknown device {a.device!r}; valid: {', '.join(DEVICES)}")
    if a.split not in SPLITS:
        raise UserError(f"unknown split {a.split!r}; valid: {', '.join(SPLITS)}")
    for name in ("tries", "seeds", "steps", "plan_horizon", "replan_every", "max_episode_steps", "max_episodes",
                 "threads"):
        v = getattr(a, name)
        if v is not None and v <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive (got {v})")
    if a.seeds is not None and a.seeds > 998:
        raise UserError(f"--seeds must be at most 998 (got {a.seeds})")
    if a.guide is not None:
        if not Path(a.guide).is_file():
            raise UserError(f"--guide {a.guide}: no such file")
        from methods.guidance import check_guidance_source  # untrusted code: checked before anything runs

        problems = check_guidance_source(Path(a.guide).read_text(errors="replace"), filename=a.guide)
        if problems:
            raise UserError(f"guidance file {a.guide} refused: " + "; ".join(p.format(a.guide) for p in problems))


def spec_from_args(a) -> RunSpec:
    """The command line's names turned into the run, once (`resolve_run`), with its checked `--set` overrides."""
    from bench.evaluation.run_spec import MethodUnavailable, SpeedOptions, resolve_run
    from bench.presets import UnknownPresetError
    from bench.tasks import UnknownTaskError

    speed = SpeedOptions(denoiser="inductor" if a.compile else a.denoiser, guide_backend=a.guide_backend,
                         unet_layout=a.unet_layout)
    try:
        spec = resolve_run(a.method, a.task, a.preset, max_episode_steps=a.max_episode_steps,
                           train_steps=a.train_steps, speed=speed)
    except (UnknownPresetError, UnknownTaskError, MethodUnavailable) as e:
        raise UserError(str(e)) from None
    except ImportError as e:
        raise UserError(f"the planner registry (methods.registry) cannot be imported: {e}") from None
    if a.split == "train_side" and spec.task.split is None:
        raise UserError(f"--split train_side: task {a.task} has no half-side split, so its goals have no "
                        "training side (use a *_half task)")
    if a.device == "cuda":
        from bench.sweep.placement import cuda_status

        n, why = cuda_status()
        if n == 0:
            raise UserError(f"--device cuda: {why}")
        for flag, value in (("--denoiser", a.denoiser), ("--unet-layout", a.unet_layout)):
            if value in CPU_ONLY_SPEED:
                raise UserError(f"{flag} {value} is a CPU speed path (convolutions as CPU matrix products); on "
                                f"CUDA leave it out (denoiser jit or inductor, layout channels_first)")
    return spec.with_overrides(sampling_overrides(a.overrides, spec.method, spec.entry, spec.problem))


def options_from_args(a, argv: list[str]) -> RunOptions:
    return RunOptions(tries=a.tries, seeds=a.seeds, sampler=a.sampler, steps=a.steps, plan_horizon=a.plan_horizon,
                      replan_every=a.replan_every, split=a.split, device=a.device, data_source=a.data_source,
                      data_root=a.data_root, ckpt_dir=a.ckpt_dir, max_episodes=a.max_episodes, retrain=a.retrain,
                      shipped=a.shipped, guide=a.guide, out=a.out,
                      command_line=" ".join(["python", "-m", "bench.run", *argv]), log=_log)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _prevalidate_guide(path: str, problem) -> None:
    """Load the guide and run it on a dummy batch (a stand-in dynamics model), so a broken file fails before
    training; the planner validates it again with its real dynamics model."""
    from methods.guidance import GuideFileError, load_guide_file

    def stand_in_dynamics(s, a):
        return s + 0.0 * a.sum(-1, keepdim=True)

    try:
        guide = load_guide_file(path)
        guide.bind(problem)
        guide.validate(problem, horizon=8, dyn_model=stand_in_dynamics)
    except GuideFileError as e:
        raise UserError(" ".join(line.strip() for line in str(e).splitlines())) from None


def _check_guide(spec: RunSpec, path: str) -> None:
    """A guide file for a method that takes one, loaded and run once before any data is read or model trained."""
    try:
        cls = spec.entry.planner_class()
    except (ImportError, ValueError, TypeError) as e:
        raise UserError(f"method {spec.method} is not available: {e}") from None
    if not cls.accepts_guide_file:
        raise UserError(f"method {spec.method} takes no guide file (--guide is for the DexHandDiff family)")
    _prevalidate_guide(path, spec.problem)


def run(spec: RunSpec, options: RunOptions | None = None) -> dict:
    """Train (or reuse) the model of `spec`, evaluate it under the preset's protocol with `options`' overrides,
    write the result record to `options.out` (default `$DEXBENCH_HOME/runs`) and return it. User-facing problems
    raise `UserError` (or `bench.data.DataError`)."""
    from bench.data import state_scale
    from bench.diagnostics.gate_records import stored_verdict
    from bench.evaluation import evaluate
    from bench.evaluation.cell import MethodUnavailable, prepare_run
    from methods.accel import effective_backends
    from methods.checkpoint import CheckpointError, to_jsonable
    from methods.guidance import GuideFileError
    from methods.numerics import current as numerics_now

    o = options or RunOptions()
    log = o.log or _log
    t_start = time.perf_counter()
    if o.guide is not None:
        _check_guide(spec, o.guide)
    try:
        prep = prepare_run(spec, data_source=o.data_source, data_root=o.data_root, max_episodes=o.max_episodes,
                           ckpt_dir=o.ckpt_dir, device=o.device, train=False, log=log, lazy_data=not o.retrain,
                           shipped_only=o.shipped)
        train_info = prep.ensure_trained(o.device, o.retrain, log)
    except (MethodUnavailable, CheckpointError) as e:  # e.g. a shipped model's files that do not parse
        raise UserError(str(e)) from None
    task, preset, problem = spec.task, spec.preset, spec.problem
    planner, data, meta = prep.planner, prep.data, prep.meta
    guide_info = None
    if o.guide is not None:  # a sampling-time choice: the trained model (and its checkpoint key) stay the same
        guide_path = Path(o.guide).resolve()
        try:
            planner.set_guide(guide_path)
        except GuideFileError as e:
            raise UserError(" ".join(line.strip() for line in str(e).splitlines())) from None
        guide_info = {"file": str(guide_path), "sha256": hashlib.sha256(guide_path.read_bytes()).hexdigest()}

    cfg = prep.eval_config(tries=o.tries, seeds=o.seeds, sampler=o.sampler, steps=o.steps,
                           plan_horizon=o.plan_horizon, replan_every=o.replan_every,
                           max_episode_steps=spec.max_episode_steps, split=o.split, device=o.device)
    t_eval = time.perf_counter()
    res = evaluate(planner, task, cfg, scale=state_scale(data), method_id=spec.method, progress=log)
    eval_s = time.perf_counter() - t_eval

    record = {
        "kind": "dexbench.run",
        "format_version": 1,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command_line": o.command_line or f"bench.run.run (a library call: {spec.method} on {task.id}, {preset.name})",
        "method": spec.method,
        "task": task.id,
        "preset": preset.as_dict(),
        "planner_config": to_jsonable(planner.config),
        "planner_overrides": to_jsonable(dict(spec.planner_overrides)),
        "guide_file": guide_info,
        "predicts_states": bool(getattr(planner, "predicts_states", True)),
        "checkpoint": {"key": meta.key(), **train_info},
        "gates": stored_verdict(prep.run_dir, train_info.get("loaded_step", train_info.get("step", 0)),
                                train_info.get("shipped")),
        "dataset": {"id": data.dataset_id, "hash": data.dataset_hash, "episodes": len(data),
                    "source": o.data_source, "root": o.data_root},
        "problem": {"obs_dim": problem.obs_dim, "action_dim": problem.action_dim, "goal_dim": problem.goal_dim,
                    "cond_dim": problem.cond_dim, "guidance_scale": problem.guidance_scale,
                    "in_hand": problem.in_hand, "max_episode_steps": problem.max_episode_steps},
        "eval_config": res.config,
        "summary": res.summary,
        "per_try": res.per_try,
        "timing": res.timing,
        **{f"{k}_backend": v for k, v in effective_backends(planner, o.device).items()},
        "episodes": res.records,
        "git": git_commit(),
        "machine": machine(o.device),
        "versions": versions(),
        "numerics": numerics_now(),
        "wall_s": {"train_or_load": train_info["wall_s"], "evaluate": eval_s,
                   "total": time.perf_counter() - t_start},
    }
    out_dir = Path(o.out).expanduser() if o.out else dexbench_home() / "runs"
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = out_dir / f"{stamp}_{task.id}_{spec.method}_{preset.name}_{os.getpid()}.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(record), indent=1, allow_nan=False))
    os.replace(tmp, path)
    record["record_path"] = str(path)
    return record


def format_summary(rec: dict) -> str:
    s = rec["summary"]
    g = "n/a" if s["ghost_l2"] is None else f"{s['ghost_l2']:.3f}"
    hz = "n/a" if s.get("control_hz") is None else f"{s['control_hz']:.1f} Hz"
    return (f"{rec['method']} on {rec['task']} ({rec['preset']['name']}): success {s['success_mean']:.3f} ± "
            f"{s['success_std']:.3f} over {len(s['success_per_try'])} tries x "
            f"{s['episodes'] // max(len(s['success_per_try']), 1)} seeds; ghost L2 {g}; plan "
            f"{s['plan_ms_mean']:.1f} ms (batched); control {hz} (batch 1)\nrecord: {rec['record_path']}")


def main(argv: list[str] | None = None) -> int:
    """The command line: parse, resolve the names once (`spec_from_args`), then `run`."""
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        a = _parser().parse_args(argv_list)
        _check_flags(a)
        spec = spec_from_args(a)
        if a.threads is not None:
            import torch

            torch.set_num_threads(a.threads)
        from methods.numerics import Numerics

        Numerics(tf32=a.tf32, deterministic=a.deterministic).apply()
        from bench.data import DataError

        try:
            rec = run(spec, options_from_args(a, argv_list))
        except DataError as e:
            raise UserError(str(e)) from None
        if a.json:
            print(json.dumps(rec))
        else:
            print(format_summary(rec))
        return 0
    except UserError as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; training resumes from its last checkpoint when the same command is rerun",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
