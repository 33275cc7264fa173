#!/usr/bin/env bash
# One door model of the `lean` preset trained in stages; at each stage it is evaluated on its training goal
# (open 90, tune seeds, 1 try x 10) and put through the training gates, so every number is a point of a curve.
# Resumable: a stage whose gates record exists is skipped, and training resumes from the last checkpoint. A
# skipped stage's records may come from an earlier run of the same key (another machine, say): check their git and
# machine fields. The evaluation runs before the gates, so its record's `gates` field is empty; the gates record is
# beside it.
#   scripts/lean_curve.sh METHOD            (STAGES="1000 3000 10000 ..." to choose the points)
# TASK=relocate_half SPLIT=train_side: another task's model, evaluated on its training side (the half-side tasks'
# in-distribution control); its records go to results/lean/curve/<task>/<method>.
# DATA_SOURCE=local:<dataset id> HELDOUT=<dataset id> OUT=DIR: a named data arm, gated on its own held-out set.
set -euo pipefail
cd "$(dirname "$0")/.."
METHOD=${1:?usage: scripts/lean_curve.sh METHOD}
STAGES=${STAGES:-"1000 3000 10000 20000 30000 45000 60000"}
PY=${PY:-.venv/bin/python}
TASK=${TASK:-door_open90}
SPLIT=${SPLIT:-tune}
DATA_SOURCE=${DATA_SOURCE:-dapg}
HELDOUT_ARGS=()
[ -n "${HELDOUT:-}" ] && HELDOUT_ARGS=(--heldout "$HELDOUT")
if [ "$TASK" = door_open90 ]; then OUT=${OUT:-results/lean/curve/$METHOD}; else OUT=${OUT:-results/lean/curve/$TASK/$METHOD}; fi
mkdir -p "$OUT"
for S in $STAGES; do
  [ -f "$OUT/gates_$S.json" ] && continue
  $PY -m bench.run --method "$METHOD" --task "$TASK" --preset lean --train-steps "$S" --split "$SPLIT" --tries 1 \
    --seeds 10 --threads 1 --unet-layout time_major --data-source "$DATA_SOURCE" --out "$OUT/eval_$S"
  rc=0
  $PY -m bench.diagnostics.gates --method "$METHOD" --task "$TASK" --preset lean --step "$S" --threads 1 \
    --data-source "$DATA_SOURCE" "${HELDOUT_ARGS[@]}" --out "$OUT/gates_$S.json" || rc=$?
  # exit 1 with a record = the model fails a gate: recorded, go on; anything else is an error: stop
  if [ "$rc" -gt 1 ] || [ ! -f "$OUT/gates_$S.json" ]; then echo "gates failed to run at step $S (rc $rc)" >&2; exit 1; fi
done
