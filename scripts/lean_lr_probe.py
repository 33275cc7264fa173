"""The learning-rate arm of results/lean/lr_probe/: the lean preset's door model with another Adam lr.

    .venv/bin/python scripts/lean_lr_probe.py train METHOD STEPS LR       # train to STEPS (no evaluation)
    .venv/bin/python scripts/lean_lr_probe.py gates METHOD STEP LR OUT    # the training gates of that checkpoint

The arm's model key is the lean preset's with `lr` changed, so the arm whose lr the preset adopts is the preset's
model and continues under scripts/lean_curve.sh.
"""
import dataclasses
import json
import sys

import torch


def arm(lr: float):
    from bench.presets import get_preset

    p = get_preset("lean")
    return dataclasses.replace(p, train=dataclasses.replace(p.train, lr=lr)).with_speed_options(unet_layout="time_major")


def main(argv):
    torch.set_num_threads(1)
    cmd, method = argv[0], argv[1]
    if cmd == "train":
        from bench.evaluation.cell import prepare

        steps, lr = int(argv[2]), float(argv[3])
        preset = arm(lr).with_train_steps(steps)
        prep = prepare(method, "door_open90", preset, data_source="dapg", train=True, log=print)
        print("trained", prep.run_dir)
    elif cmd == "gates":
        from bench.diagnostics.gates import gates_for, summary

        step, lr, out = int(argv[2]), float(argv[3]), argv[4]
        rec = gates_for(method, "door_open90", arm(lr), step=step, data_source="dapg")
        rec["arm"] = {"lr": lr}
        print(summary(rec))
        with open(out, "w") as f:
            f.write(json.dumps(rec, indent=1) + "\n")
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
