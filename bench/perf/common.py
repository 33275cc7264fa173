"""What every timing module shares: the summary statistics of repeated timings and the plain-text table they print.

One of each, so every benchmark reports a median (and its spread) the same way."""
from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence


def fmt(value, spec: str) -> str:
    """``format(value, spec)``, or ``-`` for a missing value."""
    return "-" if value is None else format(value, spec)


def median(xs: Sequence[float]) -> float | None:
    return float(statistics.median(xs)) if len(xs) else None


def median_iqr(xs: Sequence[float]) -> tuple[float | None, float | None]:
    """The median and the interquartile range (inclusive quartiles; 0 for one value, None for none)."""
    if not xs:
        return None, None
    if len(xs) < 2:
        return float(xs[0]), 0.0
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return float(statistics.median(xs)), float(q[2] - q[0])


def quartiles(xs: Sequence[float], scale: float = 1.0) -> dict:
    """``{median, q1, q3, min}`` of ``xs`` times ``scale`` (exclusive quartiles; needs two values or more)."""
    q = statistics.quantiles(xs, n=4)
    return {"median": scale * statistics.median(xs), "q1": scale * q[0], "q3": scale * q[2], "min": scale * min(xs)}


def median_ms(fn: Callable[[], object], reps: int, device=None, warmup: int = 1) -> float:
    """The median wall time of ``fn()`` over ``reps`` calls after ``warmup`` calls, in ms (CUDA synchronised)."""
    sync = None
    if device is not None and getattr(device, "type", str(device)) == "cuda":
        import torch

        sync = lambda: torch.cuda.synchronize(device)  # noqa: E731
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def text_table(columns: Sequence[tuple[str, str]], rows: Sequence[Sequence[str]], *, rule: bool = True,
               footer: Sequence[str] = ()) -> str:
    """A fixed-width text table: ``columns`` are ``(header, alignment and width)`` pairs such as ``("method",
    "<18")``; a row may have one extra cell (a note), printed after the others; ``footer`` lines go last."""
    def line(cells):
        out = " ".join(format(c, spec) for c, (_, spec) in zip(cells, columns))
        extra = cells[len(columns):]
        return (out + ("  " + " ".join(extra) if any(extra) else "")).rstrip()

    head = line([h for h, _ in columns])
    lines = [head] + (["-" * len(head)] if rule else []) + [line(list(r)) for r in rows]
    return "\n".join([*lines, *footer])


__all__ = ["fmt", "median", "median_iqr", "median_ms", "quartiles", "text_table"]
