#!/usr/bin/env bash
# DexHandDiff's goal adaptation at one checkpoint of the lean curve, on held-out goals 40 and 60, tune seeds:
#  - the door oracle with the trigger its positive control validated (hinge + 20 x rate >= goal - 5, replanning
#    every step; results/lean/README.md section 6): modes none (baseline), actions (the instrument's check) and
#    ramp_door (the whole door state pinned on a ramp to the goal; freeze is left out: from a trigger this early
#    the scripted freeze hold stops the door short, so pinning the frozen state is no valid oracle);
#  - the sampling laws at the protocol's replanning: the default law, unguided, Eq. 5 at alpha 0.1 and 1;
#  - the Jacobian probe (no simulator).
# The coupling against the linear-Gaussian reference is in the gates record of the same step.
#   scripts/lean_adaptation.sh STEP        (OUT=DIR; a record already there is kept)
# DATA_SOURCE=local:<dataset id>: the model of a named data arm (OUT should then name the arm).
set -euo pipefail
cd "$(dirname "$0")/.."
S=${1:?usage: scripts/lean_adaptation.sh STEP}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-results/lean/adaptation/step_$S}
mkdir -p "$OUT"
DATA_SOURCE=${DATA_SOURCE:-dapg}
COMMON=(--preset lean --train-steps "$S" --data-source "$DATA_SOURCE" --goals 40 60 --tries 1 --seeds 10)
for MODE in none actions ramp_door; do
  [ -f "$OUT/oracle_$MODE.json" ] && continue
  $PY -m bench.diagnostics.guidance oracle --mode "$MODE" --margin 5 --lead 20 --replan-every 1 "${COMMON[@]}" \
    --out "$OUT/oracle_$MODE.json"
done
EQ5='guide_target="mean";scale_by_variance=true;guide_max_step=null'
$PY -m bench.diagnostics.guidance sweep "default=" 'none=guide="none"' "eq5_a0.1=$EQ5;guidance_scale=0.1" \
  "eq5_a1=$EQ5;guidance_scale=1" "${COMMON[@]}" --out-dir "$OUT/sweep"
[ -f "$OUT/jacobian.json" ] || $PY -m bench.diagnostics.guidance jacobian --preset lean --train-steps "$S" \
  --data-source "$DATA_SOURCE" --out "$OUT/jacobian.json"
