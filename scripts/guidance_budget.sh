#!/bin/bash
# The training-budget question, on held-out door goals only (open 40 and 80 degrees, tune-split seeds, 1 try x 10
# seeds): the cpu-preset DexHandDiff model evaluated at each step count in STEPS, trained on from one to the next
# (bench.run --train-steps resumes the same model; each finished run's last checkpoint is kept), plus the sim-free
# plan diagnostics (does a plan's end follow the goal?) at each step count.
# Usage: scripts/guidance_budget.sh            (STEPS="3000 4500 6000" by default; THREADS=2)
# Needs the 5000-episode DAPG door set: `make data-door-full`. Resumable: finished records are skipped.
cd "$(dirname "$0")/.."
OUT=${OUT:-results/cpu/budget}
STEPS=${STEPS:-3000 4500 6000}
THREADS=${THREADS:-2}
mkdir -p "$OUT"
for n in $STEPS; do
  for ang in 40 80; do
    f="$OUT/dexhanddiff_${n}_a${ang}"
    [ -f "$f.json" ] || OMP_NUM_THREADS=$THREADS .venv/bin/python -m bench.run --method dexhanddiff \
      --task door_open@$ang --preset cpu --data-source dapg --split tune --tries 1 --seeds 10 --threads "$THREADS" \
      --train-steps "$n" --json > "$f.json" 2> "$f.log" || { echo "$f failed: see $f.log"; rm -f "$f.json"; exit 1; }
  done
  f="$OUT/plan_diag_${n}.json"
  [ -f "$f" ] || OMP_NUM_THREADS=$THREADS .venv/bin/python -m bench.diagnostics.plan --train-steps "$n" \
    default= none=guide=none > "$f" || { echo "$f failed"; rm -f "$f"; exit 1; }
done
python3 - "$OUT" $STEPS <<'PY'
import json, statistics as st, sys
out = sys.argv[1]
for n in sys.argv[2:]:
    for ang in (40, 80):
        d = json.load(open(f"{out}/dexhanddiff_{n}_a{ang}.json")); s = d["summary"]; eps = d["episodes"]
        hinge = st.median(e["final_goal_quantity"][0] * 57.2958 for e in eps)
        print(f"{n:>6} steps open {ang}: success {s['success_mean']:.1f}, median final hinge {hinge:.0f} deg, "
              f"ghost L2 {s['ghost_l2']:.2f}")
PY
