"""Performance benchmarks: control frequency, training throughput, peer pipelines, per-layer timings.

Nothing in the harness's core imports this package; its modules time the core and write JSON that anyone can
rerun (`results/benchmarks/`). `python -m bench.perf.efficiency` is the entry point `make efficiency` uses.
"""
