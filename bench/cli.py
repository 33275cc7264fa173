"""`dexbench`: one entry point for the harness's commands (each is also `python -m <module>`).

    dexbench run ...            bench.run: one method on one task (train or reuse, evaluate, record)
    dexbench sweep ...          bench.sweep: the paper's tables (train each model once, evaluate every cell)
    dexbench report ...         bench.report: render tables from a results store
    dexbench tasks ...          bench.tasks: the task ids, or one task's goal, split, rule and layout
    dexbench data adroit ...    data_collection.adroit: DAPG / human / Minari Adroit datasets
    dexbench data block ...     data_collection.block: the TQC+HER block expert (train, collect)
    dexbench diag gates ...     bench.diagnostics.gates: has a model learned to denoise?
    dexbench diag oracle ...    bench.diagnostics.oracle_control: the door oracle's positive control
    dexbench diag guidance ...  bench.diagnostics.guidance: DexHandDiff's goal adaptation on the door
    dexbench diag data-prior .. bench.diagnostics.data_prior: what imitating the data scores on each goal
    dexbench gpu-smoke ...      bench.perf.gpu_smoke: every GPU path once, and the training throughput
"""
from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "run": "bench.run",
    "sweep": "bench.sweep",
    "report": "bench.report",
    "tasks": "bench.tasks.__main__",
    "gpu-smoke": "bench.perf.gpu_smoke",
}
GROUPS = {
    "data": {"adroit": "data_collection.adroit", "block": "data_collection.block.__main__"},
    "diag": {"gates": "bench.diagnostics.gates", "oracle": "bench.diagnostics.oracle_control",
             "guidance": "bench.diagnostics.guidance", "data-prior": "bench.diagnostics.data_prior"},
}


def _usage() -> str:
    return __doc__.split("\n\n")[1]


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print("usage: dexbench COMMAND [ARGS]\n\n" + _usage())
        return 0 if args else 2
    cmd, rest = args[0], args[1:]
    if cmd in GROUPS:
        sub = GROUPS[cmd]
        if not rest or rest[0] not in sub:
            print(f"error: dexbench {cmd} needs one of: {', '.join(sub)}", file=sys.stderr)
            return 2
        module, rest = sub[rest[0]], rest[1:]
    elif cmd in COMMANDS:
        module = COMMANDS[cmd]
    else:
        print(f"error: unknown command {cmd!r}; valid: {', '.join([*COMMANDS, *GROUPS])}", file=sys.stderr)
        return 2
    saved, sys.argv = sys.argv, [f"dexbench {cmd}", *rest]  # what argparse prints in its usage lines
    try:
        rc = importlib.import_module(module).main(rest)
    finally:
        sys.argv = saved  # a caller in the same process (a test, a notebook) keeps its own
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
