#!/usr/bin/env bash
# The push-T pixel learning curves of docs/results/pusht_pixels.md and the pixel row of
# docs/results/success_vs_nfe.md: CFM, Diffusion Policy, COT and OT-CFM, each run to the
# row's step (success_vs_nfe.PIXEL_STEPS) of a 50,000-step schedule, two side by side (one
# core each); then success_vs_nfe.py takes the runs over and grades them on its whole
# sampler grid, and both reports are regenerated. A stopped run resumes from its last
# curve point and a finished one is skipped, so the same command restarts the work
# wherever it was:
#
#   nohup benchmarks/run_pusht_pixels.sh >> runs/pusht_pixels/chain.log 2>&1 &
#
# JOBS=1 runs one at a time. Options after the command go to every `pusht_pixels.py run`.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
RUNS=runs/pusht_pixels
NAME=cnn-d1000
JOBS=${JOBS:-2}
. .venv/bin/activate
STOP=$(cd benchmarks && python -c "import success_vs_nfe as s; print(s.PIXEL_STEPS)")
METHODS=(cfm dp cot ot)

# The demos first, once, in $JOBS processes: runs started side by side must not both collect.
(cd benchmarks && python -c "import pusht_recipe as r; from pathlib import Path
r.demo_dataset('pixels_agent_pos', 1000, 1000, Path('../$RUNS/datasets'), jobs=$JOBS)")

# Whether the run in folder $1 has a curve point at step $STOP.
reached() {
  [ -f "$1/curve.jsonl" ] && grep -q "\"step\": $STOP," "$1/curve.jsonl"
}

for method in "${METHODS[@]}"; do
  folder="$RUNS/$NAME/$method-s0"
  if reached "$folder"; then
    echo "$(date -u +%FT%TZ) $method: at step $STOP, skipped"
    continue
  fi
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
  resume=()
  [ -f "$folder/model.zip" ] && resume=(--resume)
  echo "$(date -u +%FT%TZ) $method ${resume[*]} to step $STOP"
  python benchmarks/pusht_pixels.py run --name "$NAME" --method "$method" \
    --stop-at "$STOP" "${resume[@]}" "$@" > "$RUNS/$method.log" 2>&1 &
done
wait
for method in "${METHODS[@]}"; do
  reached "$RUNS/$NAME/$method-s0" || { echo "$method did not reach step $STOP: see $RUNS/$method.log"; exit 1; }
done
python benchmarks/success_vs_nfe.py import-recipe --tasks pusht-pixels
python benchmarks/success_vs_nfe.py --tasks pusht-pixels --jobs "$JOBS"
python benchmarks/pusht_pixels.py report > /dev/null
echo "$(date -u +%FT%TZ) done"
