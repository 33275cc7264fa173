"""The ``gemm`` denoiser backend, measured: each convolution of the paper-size U-Net natively and as a time-major
matrix product, and the whole denoiser forward under eager, jit and gemm.

    python -m bench.perf.conv_gemm --json results/benchmarks/conv_gemm_cpu.json [--horizons 8 32] [--batch 1]
        [--rounds 200] [--net-rounds 60] [--threads 1]

Layers: every ``Conv1d`` / ``ConvTranspose1d`` call of a paper-size ``TemporalUnet`` (transition 67, dim 32,
mults (1, 2, 4, 8)) at each horizon, found by forward hooks with its real input shape; each is traced alone twice,
as the layer and as ``methods.accel.gemm_conv``'s product with the size rule switched off (so the product is
always used), and the two run in alternation, ``--rounds`` times (median microseconds). ``rule_picks_gemm`` says
what the rule (``MIN_WEIGHT``, ``MIN_WEIGHT_ONE_ROW``, ``MAX_ROWS``, ``MAX_ROWS_BATCHED``) does for that call: the rule was set from these numbers.

Network: one denoiser forward at batch ``--batch`` under each backend, the backends in alternation round by
round (``--net-rounds``; median and quartiles, milliseconds), with the largest absolute difference from eager.
``gemm`` runs the U-Net time-major (the frozen ``TimeMajorUnet``); ``gemm_layers`` is the channels-first rewrite
of single layers under the size rule (``gemm_copy``), which the backend uses for any other denoiser.
This machine's speed drifts by up to 2x over minutes, so only figures from one run compare.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import statistics
import sys
import time
import warnings

from bench.perf.common import quartiles
from methods.provenance import load1


def _alternate(fns: dict, rounds: int, warmup: int = 5) -> dict[str, list[float]]:
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def write_record(path, name: str, argv_list: list[str], threads: int, t0: float, blas=None, **fields) -> None:
    """The JSON of benchmark ``bench.perf.<name>``: kind, time, command line, provenance (the machine with the
    BLAS build), threads, wall time, ``fields`` (``methods.provenance.write_record``)."""
    from methods.provenance import machine, write_record

    record = {"kind": f"dexbench.{name}", "format_version": 1,
              "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
              "machine": {**machine("cpu"), **({"blas": blas} if blas is not None else {})}, "threads": threads,
              **{k: v for k, v in fields.items() if k not in ("layers", "network")},
              "wall_s": time.perf_counter() - t0, **{k: v for k, v in fields.items() if k in ("layers", "network")}}
    write_record(record, path, module=f"bench.perf.{name}", argv=argv_list)


def paper_unet(transition_dim: int = 67):
    import torch

    from methods.backbone.unet import TemporalUnet

    torch.manual_seed(0)
    return TemporalUnet(transition_dim, dim=32, dim_mults=(1, 2, 4, 8)).eval()


def conv_calls(net, horizon: int, batch: int) -> list[tuple[str, object, tuple]]:
    """(module name, layer, input shape) of every convolution call in one forward, in call order."""
    import torch
    from torch import nn

    calls, hooks = [], []
    for name, m in net.named_modules():
        if type(m) in (nn.Conv1d, nn.ConvTranspose1d):
            hooks.append(m.register_forward_hook(
                lambda mod, inp, out, name=name: calls.append((name, mod, tuple(inp[0].shape)))))
    try:
        with torch.no_grad():
            net(torch.randn(batch, horizon, net.transition_dim), torch.zeros(batch, dtype=torch.long))
    finally:
        for h in hooks:
            h.remove()
    return calls


def measure_layers(net, horizon: int, batch: int, rounds: int) -> list[dict]:
    import torch
    from torch import nn

    from methods.accel import gemm_conv as gc

    out = []
    for name, layer, shape in conv_calls(net, horizon, batch):
        x = torch.randn(shape)
        wrapped = (gc.GemmConv1d if type(layer) is nn.Conv1d else gc.GemmConvTranspose1d)(layer).eval()
        with torch.no_grad():
            rows = batch * (shape[2] if type(layer) is nn.ConvTranspose1d else layer(x).shape[2])
            picks = gc.uses_gemm(wrapped, shape)
            saved = gc.MIN_WEIGHT, gc.MIN_WEIGHT_ONE_ROW, gc.MAX_ROWS, gc.MAX_ROWS_BATCHED
            gc.MIN_WEIGHT, gc.MIN_WEIGHT_ONE_ROW = 0, 0  # always the product, for the timing
            gc.MAX_ROWS = gc.MAX_ROWS_BATCHED = 1 << 62
            try:
                native = torch.jit.freeze(torch.jit.trace(nn.Sequential(layer).eval(), (x,)))
                gemm = torch.jit.freeze(torch.jit.trace(wrapped, (x,)))
                diff = float((native(x) - gemm(x)).abs().max())
                t = _alternate({"native": lambda: native(x), "gemm": lambda: gemm(x)}, rounds)
            finally:
                gc.MIN_WEIGHT, gc.MIN_WEIGHT_ONE_ROW, gc.MAX_ROWS, gc.MAX_ROWS_BATCHED = saved
        nat, gem = 1e6 * statistics.median(t["native"]), 1e6 * statistics.median(t["gemm"])
        out.append({"horizon": horizon, "batch": batch, "module": name, "kind": type(layer).__name__,
                    "c_in": layer.in_channels, "c_out": layer.out_channels, "kernel": layer.kernel_size[0],
                    "stride": layer.stride[0], "input_shape": list(shape), "rows": rows,
                    "weight_numel": layer.weight.numel(), "native_us": nat, "gemm_us": gem, "gemm_over_native": gem / nat,
                    "rule_picks_gemm": picks, "max_abs_diff": diff})
    return out


def measure_network(net, horizon: int, batch: int, rounds: int) -> dict:
    import torch

    from methods.accel.denoiser import TracedDenoiser, make_backend
    from methods.accel.gemm_conv import gemm_copy

    x = torch.randn(batch, horizon, net.transition_dim)
    t = torch.full((batch,), 10, dtype=torch.long)
    fns, outs = {}, {}
    models = {name: make_backend(name, net) or net for name in ("eager", "jit", "gemm")}
    models["gemm_layers"] = TracedDenoiser(net, rewrite=gemm_copy, name="gemm_layers")  # any other denoiser's path
    with torch.no_grad():
        ref = net(x, t)
        for name, model in models.items():
            outs[name] = model(x, t)
            fns[name] = lambda model=model: model(x, t)
        times = _alternate(fns, rounds)
    rec = {"horizon": horizon, "batch": batch, "rounds": rounds}
    for name in fns:
        rec[name] = {**quartiles(times[name], 1e3), "max_abs_diff_vs_eager": float((outs[name] - ref).abs().max())}
    rec["gemm_speedup_vs_jit"] = rec["jit"]["median"] / rec["gemm"]["median"]
    rec["gemm_speedup_vs_eager"] = rec["eager"]["median"] / rec["gemm"]["median"]
    rec["gemm_speedup_vs_gemm_layers"] = rec["gemm_layers"]["median"] / rec["gemm"]["median"]
    return rec


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.perf.conv_gemm", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default="results/benchmarks/conv_gemm_cpu.json")
    p.add_argument("--horizons", type=int, nargs="+", default=[8, 32])
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--rounds", type=int, default=200, help="alternating timed calls per layer")
    p.add_argument("--net-rounds", type=int, default=60, help="alternating timed forwards per backend")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--skip-layers", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    p = _parser()
    a = p.parse_args(argv_list)
    if a.net_rounds < 2 or a.rounds < 2:
        p.error("--rounds and --net-rounds must be at least 2 (the record gives quartiles)")
    import torch

    from methods.accel import gemm_conv as gc

    torch.set_num_threads(a.threads)
    warnings.simplefilter("ignore", torch.jit.TracerWarning)
    net = paper_unet()
    load_before, t0 = load1(), time.perf_counter()
    layers, nets = [], []
    for h in a.horizons:
        if not a.skip_layers:
            layers += measure_layers(net, h, a.batch, a.rounds)
        nets.append(measure_network(net, h, a.batch, a.net_rounds))
        n = nets[-1]
        print(f"H={h} batch {a.batch}: eager {n['eager']['median']:.2f} ms, jit {n['jit']['median']:.2f}, "
              f"gemm {n['gemm']['median']:.2f} (x{n['gemm_speedup_vs_jit']:.2f} vs jit; max |diff| vs eager "
              f"{n['gemm']['max_abs_diff_vs_eager']:.1e}), gemm_layers {n['gemm_layers']['median']:.2f}")
    for r in layers:
        print(f"H={r['horizon']} {r['module']:<18} {r['kind']:<15} {r['c_in']:>3}->{r['c_out']:<3} k{r['kernel']} "
              f"s{r['stride']} rows {r['rows']:>3}: native {r['native_us']:7.1f} us, gemm {r['gemm_us']:7.1f} "
              f"(x{r['gemm_over_native']:.2f}){'  <- rule' if r['rule_picks_gemm'] else ''}")
    write_record(a.json, "conv_gemm", argv_list, a.threads, t0,
                 blas=torch.__config__.show().split("\n")[3].strip() if torch.__config__.show() else None,
                 rule={"min_weight": gc.MIN_WEIGHT, "min_weight_one_row": gc.MIN_WEIGHT_ONE_ROW,
                       "max_rows": gc.MAX_ROWS, "max_rows_batched": gc.MAX_ROWS_BATCHED},
                 load={"loadavg_1min_before": load_before, "loadavg_1min_after": load1()},
                 network=nets, layers=layers)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
