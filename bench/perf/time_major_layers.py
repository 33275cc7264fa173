"""The training speed option ``unet_layout="time_major"``, layer by layer: every convolution of the paper-size
U-Net at the training batch, forward + backward, natively (on the channels-last view of time-major memory) and as
``methods.accel.time_major``'s per-position products (a 1x1 convolution: one linear layer), alternating; and
Mish, native against the one-exponential version. ``uses_product`` (``MAX_PRODUCT_LENGTH``,
``MIN_PRODUCT_WEIGHT``) was set from these numbers.

    python -m bench.perf.time_major_layers --json results/benchmarks/time_major_layers_cpu.json [--batch 256]
        [--horizon 32] [--rounds 10] [--threads 1]

Whole training steps (with the optimiser, per planner, losses compared) are ``bench.perf.train_speed``'s job.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

from bench.perf.conv_gemm import _alternate, conv_calls, paper_unet, write_record
from methods.provenance import load1


def _forced(tm, product: bool):
    """A context that makes ``time_major.conv`` use the products for every layer it can (True) or none (False)."""
    import contextlib

    @contextlib.contextmanager
    def ctx():
        old = tm.MAX_PRODUCT_LENGTH, tm.MIN_PRODUCT_WEIGHT
        tm.MAX_PRODUCT_LENGTH, tm.MIN_PRODUCT_WEIGHT = (10**9, 0) if product else (0, 10**18)
        try:
            yield
        finally:
            tm.MAX_PRODUCT_LENGTH, tm.MIN_PRODUCT_WEIGHT = old
    return ctx()


def measure_layers(net, horizon: int, batch: int, rounds: int) -> list[dict]:
    import torch
    from torch import nn

    from methods.accel import time_major as tm

    seen: dict[tuple, dict] = {}
    for name, layer, shape in conv_calls(net, horizon, 2):
        transposed = isinstance(layer, nn.ConvTranspose1d)
        c_in = layer.weight.shape[0] if transposed else layer.weight.shape[1]
        key = (type(layer).__name__, tuple(layer.weight.shape), layer.stride[0], layer.padding[0], shape[2])
        if key in seen:
            seen[key]["calls"] += 1
            continue
        seen[key] = {"module": name, "layer": layer, "kind": key[0], "c_in": c_in, "c_out": layer.out_channels,
                     "kernel": layer.kernel_size[0], "stride": key[2], "length": key[4], "calls": 1}
    rows = []
    for r in seen.values():
        layer = r.pop("layer")
        h = torch.randn(batch, r["length"], r["c_in"], requires_grad=True)

        def step(product: bool, layer=layer, h=h):
            if product:
                with _forced(tm, True):
                    y = tm.conv(layer, h)
            else:
                y = tm.native_conv(layer, h)
            y.backward(torch.ones_like(y))

        times = _alternate({"native": lambda: step(False), "product": lambda: step(True)}, rounds, warmup=2)
        native, product = (1e3 * statistics.median(times[k]) for k in ("native", "product"))
        k1 = r["kernel"] == 1 and r["stride"] == 1 and r["kind"] == "Conv1d"
        rows.append({**r, "native_ms": native, "product_ms": product, "product_over_native": product / native,
                     "path": "linear" if k1 else
                     ("product" if tm.uses_product(r["c_in"], r["c_out"], r["kernel"], r["length"]) else "native")})
    return rows


def measure_mish(batch: int, rounds: int) -> dict:
    import torch
    import torch.nn.functional as F

    from methods.accel import time_major as tm

    x = torch.randn(batch, 4, 256, requires_grad=True)  # one deep-level activation of the paper's U-Net
    g = torch.randn(batch, 4, 256)
    times = _alternate({"native": lambda: F.mish(x).backward(g), "one_exp": lambda: tm.mish(x).backward(g)},
                       rounds, warmup=3)
    native, fast = (1e3 * statistics.median(times[k]) for k in ("native", "one_exp"))
    return {"elements": x.numel(), "native_ms": native, "one_exp_ms": fast, "speedup": native / fast}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.perf.time_major_layers", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default="results/benchmarks/time_major_layers_cpu.json")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=int, default=32)
    p.add_argument("--rounds", type=int, default=10, help="alternating timed forward+backward per layer")
    p.add_argument("--threads", type=int, default=1)
    return p


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv_list)
    import torch

    from methods.accel import time_major as tm

    torch.set_num_threads(a.threads)
    load_before, t0 = load1(), time.perf_counter()
    layers = measure_layers(paper_unet(), a.horizon, a.batch, a.rounds)
    mish = measure_mish(a.batch, 4 * a.rounds)
    for r in layers:
        print(f"{r['kind']:<15} {r['c_in']:>3}->{r['c_out']:<3} k{r['kernel']} s{r['stride']} L{r['length']:>3} "
              f"x{r['calls']}: native {r['native_ms']:6.2f} ms, product {r['product_ms']:6.2f} "
              f"(x{r['product_over_native']:.2f}) -> {r['path']}")
    print(f"mish fwd+bwd on {mish['elements']} numbers: native {mish['native_ms']:.2f} ms, one-exp "
          f"{mish['one_exp_ms']:.2f} (x{mish['speedup']:.2f})")
    write_record(a.json, "time_major_layers", argv_list, a.threads, t0,
                 settings={"batch": a.batch, "horizon": a.horizon, "rounds": a.rounds},
                 rule={"max_product_length": tm.MAX_PRODUCT_LENGTH, "min_product_weight": tm.MIN_PRODUCT_WEIGHT},
                 load={"loadavg_1min_before": load_before, "loadavg_1min_after": load1()}, mish=mish, layers=layers)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
