"""How much do a door set's actions say about where the door goes? The data side of the gates' coupling measurement.

    python -m bench.diagnostics.data_coupling --train DATASET_ID --test DATASET_ID [--preset lean] [--out FILE]

The linear-Gaussian reference (`bench.diagnostics.gates.GaussianReference`) is the best linear x0 estimate from a
noised window. Its coupling is how much the first 8 actions it predicts move when x_t's goal quantity (the hinge)
moves by one normalised unit. That is a property of the data, not of any network. A guided planner adapts only
through that dependence. A set whose recorded actions carry sampling noise that has nothing to do with the door (the
DAPG policy's mean explains R^2 = 0.42 of its sampled actions) should couple less than the same expert's
deterministic set (`python -m data_collection.adroit --deterministic`).

The reference is fitted on `--train`'s windows and measured on `--test`'s (other episodes), with the window
layout and normalisers of the preset's DexHandDiff fitted to `--train`. No network is trained or used. Per noise
level it reports the reference's coupling and its held-out x0 errors on the states and the actions.
"""
from __future__ import annotations

import argparse
import sys

from bench.diagnostics.gates import GateConfig, GaussianReference, coupling, denoising_errors, sample_windows


def measure(train_id: str, test_id: str, *, preset: str = "lean", task: str = "door_open90",
            data_source: str = "dapg", data_root=None, cfg: GateConfig = GateConfig()) -> dict:
    from bench.data import training_episodes
    from bench.evaluation.cell import prepare
    from bench.presets import get_preset
    from bench.tasks import get_task

    spec = get_task(task)
    train = training_episodes(spec, data_source, data_root, dataset_id=train_id)
    test_eps = training_episodes(spec, data_source, data_root, dataset_id=test_id)
    prep = prepare("dexhanddiff", spec, get_preset(preset), data_source=data_source, data_root=data_root,
                   train=False, data=train)
    planner = prep.planner.eval()
    planner.fit_normalizers(train)
    test = planner.diffusion_inputs(sample_windows(planner, test_eps, cfg.windows, cfg.seed))
    fit = planner.diffusion_inputs(sample_windows(planner, train, cfg.fit_windows, cfg.seed + 1))
    reference = GaussianReference(fit, planner.diffusion.alphas_cumprod)
    errors = denoising_errors(planner, test, reference, cfg.seed)
    per_t = [{"t": r["t"], "state": r["ref_state"], "action": r["ref_action"]} for r in errors["per_t"]]
    return {"kind": "dexbench.data_coupling", "format_version": 1, "preset": preset, "task": spec.id,
            "config": {"windows": cfg.windows, "fit_windows": cfg.fit_windows, "seed": cfg.seed},
            "train_data": {"id": train.dataset_id, "hash": train.dataset_hash, "episodes": len(train)},
            "test_data": {"id": test_eps.dataset_id, "hash": test_eps.dataset_hash, "episodes": len(test_eps)},
            "coupling": coupling(planner, test, reference, seed=cfg.seed, network=False),
            "reference_errors": per_t}


def summary(rec: dict) -> str:
    lines = [f"{rec['train_data']['id']} ({rec['train_data']['episodes']} episodes) -> {rec['test_data']['id']}",
             "  t   coupling  state_err  action_err"]
    for c, e in zip(rec["coupling"]["per_t"], rec["reference_errors"]):
        lines.append(f"  {c['t']:2d}  {c['reference']:.5f}  {e['state']:.5f}  {e['action']:.5f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from methods.provenance import write_record

    p = argparse.ArgumentParser(prog="python -m bench.diagnostics.data_coupling", description=__doc__.split("\n\n")[0])
    p.add_argument("--train", required=True, help="dataset id the reference is fitted on")
    p.add_argument("--test", required=True, help="dataset id it is measured on (other episodes)")
    p.add_argument("--preset", default="lean")
    p.add_argument("--data-source", default="dapg")
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rec = measure(a.train, a.test, preset=a.preset, data_source=a.data_source, data_root=a.data_root)
    print(summary(rec), file=sys.stderr)
    write_record(rec, a.out, module="bench.diagnostics.data_coupling", argv=argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
