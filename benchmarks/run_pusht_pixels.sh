#!/usr/bin/env bash
# The push-T pixel learning curves, one run after another on one core: COT, CFM, Diffusion
# Policy, then COT at K = 16 and 256, each graded on the sampler grid when it finishes and
# docs/results/pusht_pixels.md regenerated. A run that stopped is resumed from its
# checkpoint and a finished one skipped, so the same command restarts the chain wherever it
# was:
#
#   nohup benchmarks/run_pusht_pixels.sh > runs/pusht_pixels/chain.log 2>&1 &
#
# Options after the run list go to every `benchmarks/pusht_pixels.py run` (e.g. --steps).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
RUNS=runs/pusht_pixels
RECIPE=cnn-d1000
# name method [options]: the runs, in order.
CHAIN=(
  "$RECIPE cot"
  "$RECIPE cfm"
  "$RECIPE dp"
  "$RECIPE-k16 cot --n-clusters 16"
  "$RECIPE-k256 cot --n-clusters 256"
)

# Whether the run in folder $1 has its last curve point at its planned steps.
finished() {
  python - "$1" <<'PY'
import json, sys
from pathlib import Path
folder = Path(sys.argv[1])
curve, config = folder / "curve.jsonl", folder / "config.json"
if not (curve.exists() and config.exists()):
    sys.exit(1)
points = [json.loads(line) for line in curve.read_text().splitlines() if line]
sys.exit(0 if points and points[-1]["step"] == json.loads(config.read_text())["steps"] else 1)
PY
}

. .venv/bin/activate
for entry in "${CHAIN[@]}"; do
  read -r name method options <<<"$entry"
  folder="$RUNS/$name/$method-s0"
  if finished "$folder"; then
    echo "$(date -u +%FT%TZ) $name $method: finished, skipped"
    continue
  fi
  resume=()
  [ -f "$folder/model.zip" ] && resume=(--resume)
  echo "$(date -u +%FT%TZ) $name $method ${resume[*]} ${options:-}"
  # shellcheck disable=SC2086  # options are words
  nice -n 10 python benchmarks/pusht_pixels.py run --name "$name" --method "$method" \
    ${options:-} "${resume[@]}" "$@"
  # The finished model on the whole sampler grid (Euler 1 / midpoint 2 / 4, DDIM 10 / 20 /
  # 100), then the report regenerated from everything so far.
  nice -n 10 python benchmarks/pusht_recipe.py samplers --out "$RUNS" --runs "$name/$method-s0"
  python benchmarks/pusht_pixels.py report > /dev/null
done
echo "$(date -u +%FT%TZ) chain done"
