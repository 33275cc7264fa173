"""The cell planning's former name: it is `bench.cells` (shared by the sweep and the report, so neither imports
the other); this keeps `bench.sweep.plan` importable for code that names it."""
from bench.cells import (PlannedCell, SweepPlan, cell_preset_spec, denoiser_spec, model_identity,  # noqa: F401
                         numerics_spec, plan_sweep, recorded_dataset_identity, restrict, sampling_settings)

__all__ = ["PlannedCell", "SweepPlan", "cell_preset_spec", "denoiser_spec", "model_identity", "numerics_spec",
           "plan_sweep", "recorded_dataset_identity", "restrict", "sampling_settings"]
