#!/bin/bash
# Sampling-time settings of DexHandDiff on held-out door goals only (open 40 and 80 degrees, tune-split seeds),
# on the trained cpu-preset model: what each setting does to success, the final hinge angle and contact.
# Usage: scripts/guidance_check.sh [NAME=SETTINGS ...]   (SETTINGS: space-separated FIELD=VALUE for --set)
# The README's later rows came from:
#   scripts/guidance_check.sh "norm05=guide_max_step=null guide_max_norm=0.5" "norm2=guide_max_step=null guide_max_norm=2" \
#     "meannorm05=guide_target=mean guide_max_step=null guide_max_norm=0.5" \
#     "meanvarnorm2=guide_target=mean scale_by_variance=true guide_max_step=null guide_max_norm=2" "soft=soft_goal=true"
cd "$(dirname "$0")/.."
OUT=${OUT:-results/cpu/guidance_check}
METHOD=${METHOD:-dexhanddiff}
if [ $# -eq 0 ]; then set -- "default=" "none=guide=none" "goal=guide=goal" "a500=guidance_scale=500" \
  "a2000=guidance_scale=2000" "cap05=guide_max_step=0.05" "cap02=guide_max_step=0.2"; fi
for spec in "$@"; do
  name=${spec%%=*}; sets=${spec#*=}
  args=(); for s in $sets; do args+=(--set "$s"); done
  for ang in 40 80; do
    f="$OUT/${METHOD}_${name}_a${ang}"
    [ -f "$f.json" ] || OMP_NUM_THREADS=1 .venv/bin/python -m bench.run --method "$METHOD" --task door_open@$ang \
      --preset cpu --data-source dapg --split tune --tries 1 --seeds 10 --threads 1 "${args[@]}" --json \
      > "$f.json" 2> "$f.log" || { echo "$f failed: see $f.log"; rm -f "$f.json"; continue; }
    python3 - "$f.json" "$name" "$ang" <<'PY'
import json, statistics as st, sys
d = json.load(open(sys.argv[1])); s = d["summary"]; eps = d["episodes"]
hinge = sorted(round(e["final_goal_quantity"][0] * 57.2958) for e in eps)
print(f"{sys.argv[2]:>8} open{sys.argv[3]}: SR {s['success_mean']:.1f} ghost {s['ghost_l2']:.2f} "
      f"hinge {hinge} min-contact {st.median(e['min_contact_distance'] for e in eps):.3f}")
PY
  done
done
