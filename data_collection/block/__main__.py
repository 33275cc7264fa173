"""python -m data_collection.block {train,export-learner,collect,curve} ...

See data_collection/block/__init__.py."""
from __future__ import annotations

import argparse
import json
import sys

from data_collection.minari_io import DatasetError


class UserError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def _parser():
    from data_collection.block.config import CONFIGS

    p = _Parser(prog="python -m data_collection.block", description="Shadow Hand block expert: train and collect")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser)
    t = sub.add_parser("train", help="train TQC+HER on HandManipulateBlockRotateZ-v1 (resumes from the last checkpoint)")
    t.add_argument("--config", default="fast", help=f"one of {', '.join(CONFIGS)} (default fast)")
    t.add_argument("--steps", type=int, default=3_000_000, help="total env steps (default 3e6)")
    t.add_argument("--run-dir", default=None, help="default $DEXBENCH_HOME/block_expert or ~/.cache/dexbench/block_expert")
    t.add_argument("--eval-every", type=int, default=25_000)
    t.add_argument("--eval-episodes", type=int, default=100, help="seeded 0..N-1 on a separate env (default 100)")
    t.add_argument("--checkpoint-every", type=int, default=25_000)
    t.add_argument("--log-every", type=int, default=2_000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="auto", help="auto (GPU when present), cpu or cuda")
    t.add_argument("--max-minutes", type=float, default=None, help="checkpoint and stop after this long")
    t.add_argument("--target", type=float, default=0.9, help="eval success at which actor.safetensors is written")
    t.add_argument("--stop-at-target", action="store_true", help="stop once the evaluation reaches --target")
    t.add_argument("--torch-threads", type=int, default=None, help="override the config's CPU torch threads "
                   "(1 when other processes share the 2 cores: 2 threads then thrash)")
    t.add_argument("--init-from", default=None, metavar="CKPT_DIR",
                   help="start a new run (in --run-dir) from another run's checkpoint folder; the config may change "
                        "only the optimisation settings (learning rate, batch size, tau, gradient steps)")
    t.add_argument("--learner", default=None, metavar="DIR",
                   help="with no checkpoint in --run-dir, resume from this compact learner (default: the committed "
                        "results/block_expert/learner/ when it exists); its identity must match the config")
    t.add_argument("--no-learner", action="store_true", help="with no checkpoint in --run-dir, start fresh")
    t.add_argument("--warmup-steps", type=int, default=10_000,
                   help="after resuming from a learner: env steps of the current policy that refill the empty "
                        "replay buffer before any update (they count as env steps; default 10000)")
    t.add_argument("--save-learner", default=None, metavar="DIR",
                   help="write the compact learner there when the session ends (e.g. results/block_expert/learner)")
    t.add_argument("--quiet", action="store_true")
    x = sub.add_parser("export-learner", help="write a run folder's latest checkpoint as the compact, committable "
                                              "learner (safetensors + JSON, no replay buffer)")
    x.add_argument("--run-dir", required=True)
    x.add_argument("--out", default=None, help="default results/block_expert/learner (in the repository)")
    v = sub.add_parser("curve", help="learning-curve figure of one or more training run folders")
    v.add_argument("runs", nargs="+")
    v.add_argument("--out", default="results/block_expert/learning_curve.png")
    c = sub.add_parser("collect", help="roll the expert out into a Minari dataset (successful episodes only)")
    c.add_argument("--episodes", type=int, default=5000)
    c.add_argument("--out", default=None, help="datasets root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    c.add_argument("--policy", default=None, help="actor .safetensors (+ .json beside it), or 'random' (smoke "
                                                  "tests only); default results/block_expert/actor.safetensors")
    c.add_argument("--seed", type=int, default=0, help="try i is seeded seed+i")
    c.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic actor")
    c.add_argument("--keep-all", action="store_true", help="keep failed episodes too")
    c.add_argument("--max-tries", type=int, default=None, help="cap on tries (default 20 x --episodes)")
    c.add_argument("--chunk-size", type=int, default=50)
    c.add_argument("--dataset-id", default=None)
    c.add_argument("--force", action="store_true")
    c.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    full = ["python", "-m", "data_collection.block", *argv]
    try:
        a = _parser().parse_args(argv)
        if a.cmd == "train":
            from data_collection.block.config import get_config
            from data_collection.block.train import TrainError, train

            try:
                cfg = get_config(a.config)
            except KeyError as e:
                raise UserError(str(e.args[0])) from None
            if a.torch_threads is not None:
                if a.torch_threads <= 0:
                    raise UserError("--torch-threads must be positive")
                cfg = cfg.with_changes(torch_threads=a.torch_threads)
            for name in ("steps", "eval_every", "eval_episodes", "checkpoint_every", "log_every"):
                if getattr(a, name) <= 0:
                    raise UserError(f"--{name.replace('_', '-')} must be positive")
            if a.device not in ("auto", "cpu", "cuda"):
                raise UserError(f"unknown device {a.device!r}; valid: auto, cpu, cuda")
            from data_collection.block.learner import default_learner

            if a.no_learner and a.learner:
                raise UserError("give --learner or --no-learner, not both")
            learner = None if a.no_learner or (a.init_from and not a.learner) else (a.learner or default_learner())
            try:
                out = train(cfg, a.steps, a.run_dir, eval_every=a.eval_every, eval_episodes=a.eval_episodes,
                            checkpoint_every=a.checkpoint_every, log_every=a.log_every, seed=a.seed, device=a.device,
                            max_minutes=a.max_minutes, target=a.target, stop_at_target=a.stop_at_target,
                            progress=not a.quiet, argv=full, init_from=a.init_from, learner=learner,
                            warmup_steps=a.warmup_steps, save_learner=a.save_learner)
            except TrainError as e:
                raise UserError(str(e)) from None
            out.pop("model")
            print(json.dumps({k: out[k] for k in ("run_dir", "steps", "stopped", "wall_s",
                                                   "session_env_steps_per_s", "best")}))
        elif a.cmd == "export-learner":
            from data_collection.block.learner import DEFAULT_DIR, MAX_BYTES, LearnerError, export_bytes, export_run
            from data_collection.block.train import TrainError

            try:
                path = export_run(a.run_dir, a.out or DEFAULT_DIR)
            except (LearnerError, TrainError) as e:
                raise UserError(str(e)) from None
            size = export_bytes(path.parent)
            print(f"wrote {path.parent} ({json.loads(path.read_text())['steps']} steps, {size / 2**20:.2f} MB"
                  f"{'' if size <= MAX_BYTES else ', OVER the 12 MB commit budget'})")
        elif a.cmd == "collect":
            from data_collection.block.collect import CollectError, collect

            if a.episodes <= 0 or a.chunk_size <= 0 or (a.max_tries is not None and a.max_tries <= 0):
                raise UserError("--episodes, --chunk-size and --max-tries must be positive")
            try:
                out = collect(a.episodes, a.out, a.policy, a.seed, not a.stochastic, a.keep_all, a.max_tries,
                              a.chunk_size, a.dataset_id, a.force, not a.quiet, argv=full)
            except CollectError as e:
                raise UserError(str(e)) from None
            print(f"wrote {out['dataset_id']} to {out['path']}: {out['kept']} episodes from {out['tries']} tries "
                  f"(success {out['success_rate']:.3f}), {out['collection_seconds']:.1f} s")
        elif a.cmd == "curve":
            from data_collection.block.curve import plot_runs

            try:
                print(f"wrote {plot_runs(a.runs, a.out)}")
            except FileNotFoundError as e:
                raise UserError(str(e)) from None
        else:
            raise UserError("give a command: train, export-learner, collect or curve")
        return 0
    except (UserError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume (train: from the last checkpoint; collect: finished "
              "chunks are kept)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
