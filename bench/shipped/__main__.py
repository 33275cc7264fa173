"""`python -m bench.shipped --method M --task T --preset P`: export a trained model into `results/<preset>/models/`."""
from __future__ import annotations

import argparse
import sys

from bench.shipped import export


def main(argv=None) -> int:
    from bench.evaluation.cell import is_trained, prepare

    p = argparse.ArgumentParser(prog="python -m bench.shipped", description="export a trained model for the repo")
    p.add_argument("--method", required=True)
    p.add_argument("--task", required=True, help="any task of the model's training data (e.g. door_open90)")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--data-source", default="auto")
    p.add_argument("--data-root", default=None)
    p.add_argument("--ckpt-dir", default=None)
    p.add_argument("--train-steps", type=int, default=None,
                   help="export the checkpoint of this step (a kept one) instead of the preset's last")
    p.add_argument("--force", action="store_true")
    p.add_argument("--note", default=None, help="how the model was trained (threads, what shared the machine)")
    a = p.parse_args(argv)
    from bench.presets import get_preset

    preset = get_preset(a.preset) if a.train_steps is None else get_preset(a.preset).with_train_steps(a.train_steps)
    prep = prepare(a.method, a.task, preset, data_source=a.data_source, data_root=a.data_root,
                   ckpt_dir=a.ckpt_dir, train=False, lazy_data=True)
    if not is_trained(prep.run_dir, prep.preset.train.steps):
        print(f"error: model {prep.model_key} is not trained in {prep.run_dir}", file=sys.stderr)
        return 2
    out = export(prep, command="python -m bench.shipped " + " ".join(argv or sys.argv[1:]), force=a.force,
                 compute_note=a.note)
    print(f"wrote {out} ({sum(f.stat().st_size for f in out.iterdir()) / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
