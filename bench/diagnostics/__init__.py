"""Diagnostics of data and trained models (each a `python -m bench.diagnostics.<name>` command).

* `gates`: has a diffusion model learned to denoise? (the training gates)
* `oracle_control`: can any controller stop the door at the goal from the oracle's trigger?
* `guidance`: DexHandDiff's goal adaptation on the door (Jacobian probe, oracle, sweeps, dynamics check)
* `plan`: what plans promise from training states (no simulator)
* `data_prior`, `door_prior`: what imitating the training data scores on each goal
* `compare_records`: are two result records the same experiment, timings aside?
"""
