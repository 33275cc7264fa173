#!/bin/bash
# horizon choice on held-out goals (door 40 and 80 deg, tune-split seeds), dexhanddiff_disc cpu model
cd "$(dirname "$0")/.."
OUT=${OUT:-results/cpu/horizon_check}
for ang in 40 80; do for hr in "8 8" "32 8" "32 32"; do
  set -- $hr; name="disc_a${ang}_h$1_r$2"
  [ -f $OUT/$name.json ] && continue
  OMP_NUM_THREADS=1 .venv/bin/python -m bench.run --method ${METHOD:-dexhanddiff_disc} --task door_open@$ang --preset cpu --data-source dapg \
    --split tune --tries 1 --seeds 10 --threads 1 --plan-horizon $1 --replan-every $2 --json > $OUT/$name.json 2> $OUT/$name.log
  python3 -c "
import json,statistics as st
d=json.load(open('$OUT/$name.json'));s=d['summary']
print('$name', 'SR', s['success_mean'], 'ghost %.2f' % s['ghost_l2'], 'hinge', sorted(round(e['final_goal_quantity'][0]*57.3) for e in d['episodes']), 'minc %.3f' % st.median(e['min_contact_distance'] for e in d['episodes']))"
done; done
