#!/bin/bash
# issue 6: does DPM-Solver++ at few steps match DDPM K=20's success? trained cpu DexHandDiff, door open-90 (the
# trained goal), tune-split seeds (reported test seeds untouched), TRIES (default 1) x 10 seeds each;
# VARIANTS: "SAMPLER STEPS" pairs, separated by commas
cd "$(dirname "$0")/.."
OUT=${OUT:-results/benchmarks/sampler_check}; mkdir -p $OUT
IFS=, read -ra variants <<< "${VARIANTS:-ddpm 20,dpmsolver++ 10,dpmsolver++ 6}"
for v in "${variants[@]}"; do
  set -- $v; name="$1_$2"
  [ -f $OUT/$name.json ] && continue
  OMP_NUM_THREADS=1 .venv/bin/python -m bench.run --method ${METHOD:-dexhanddiff_disc} --task door_open90 --preset cpu --data-source dapg \
    --split tune --tries ${TRIES:-1} --seeds 10 --threads 1 --sampler $1 --steps $2 --json > $OUT/$name.json 2> $OUT/$name.log
  python3 -c "import json;d=json.load(open('$OUT/$name.json'));s=d['summary'];print('$name', s['success_mean'], 'hz', s.get('control_hz'), 'plan_ms', s.get('plan_ms_mean'))"
done
