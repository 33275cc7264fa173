"""Evaluation of planners under the protocol (docs/protocol.md): `protocol` holds the settings (splits, seeds,
horizons, `EvalConfig`), `rollout` runs the receding-horizon episodes (`run_batch`, `evaluate`, the control
frequency), `run_spec` resolves a run's names once (`resolve_run` -> a frozen `RunSpec`) and `cell` prepares that
run (data, planner, trained model). The protocol's and the rollout's names are re-exported here."""
from bench.evaluation.protocol import (EVAL_SEED_BASE, GOAL_SIDE, SEEDS_PER_TRY,  # noqa: F401
                                       TIMING_SEED_OFFSET, EvalConfig, Horizons, episode_seed, generator_seed,
                                       horizons_for, noise_generator)
from bench.evaluation.rollout import (BatchResult, EvalResult, _call_plan, _role_dims, _state,  # noqa: F401
                                      evaluate, measure_control_frequency, run_batch)

__all__ = ["EVAL_SEED_BASE", "EvalConfig", "EvalResult", "Horizons", "episode_seed", "evaluate",
           "generator_seed", "horizons_for", "measure_control_frequency", "noise_generator", "run_batch"]
