#!/usr/bin/env bash
# Training-time prefix conditioning against the joinings, on push-T keypoints
# (docs/results/realtime_prefix.md): COT trained plainly and COT trained with
# --prefix-rows 9 (chunks that continue up to 9 known rows: the observed step and d <= 8),
# same demos, network and steps, side by side (one core each), then realtime.py evaluates
# both at fixed d = 0, 1, 2, 4 with switch / rtc / best_of_n / prefix on 50 held-out seeds.
# A finished model is kept and the evaluation's cache resumes, so the same command restarts
# the work wherever it was:
#
#   nohup benchmarks/run_realtime_prefix.sh >> runs/realtime/prefix/chain.log 2>&1 &
#
# With the argument `balanced`: the plain model and the prefix model with each weighting of
# its loss (--prefix-weighting uniform and balanced; the same demos, network, steps and
# seed), evaluated with switch and prefix on 200 held-out seeds, into its own folder and report
# (docs/results/realtime_prefix_balanced.md):
#
#   nohup benchmarks/run_realtime_prefix.sh balanced >> runs/realtime/prefix-balanced.log 2>&1 &
#
# With the argument `pointmaze`: the same three models (plain, uniform- and balanced-prefix
# COT) and Diffusion Policy trained plainly and with --prefix-rows 9, on PointMaze Medium
# (100 Hz, 8 of 16 actions executed; the small U-Net at batch 64, 4,000 steps, as
# docs/results/realtime_pointmaze-medium.md trained them), COT at Euler 1 and midpoint 2, DP
# at DDIM 20, swept at d = 0, 1, 2, 4, 6, 8 on 20 held-out seeds (`bid` with each model's
# 1,000-step checkpoint as its weak policy)
# (docs/results/realtime_pointmaze-medium-prefix.md):
#
#   nohup benchmarks/run_realtime_prefix.sh pointmaze >> runs/realtime/pointmaze-prefix.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
. .venv/bin/activate
mode=${1:-uniform}
task=pusht
common=(--task pusht --obs keypoints --method cot --preset small --steps 12000
        --eval-episodes 0 --no-progress --checkpoint-every 2000)
delays=()
case "$mode" in
  uniform) OUT=runs/realtime/prefix; models=(cot cotp); stem=realtime_prefix; episodes=50
           samplers=("COT midpoint-2" "COT-prefix midpoint-2"); joins=(switch rtc best_of_n prefix) ;;
  balanced) OUT=runs/realtime/prefix-balanced; models=(cot cotp cotpb); stem=realtime_prefix_balanced
            episodes=200  # two joinings only: room for 4x the episodes, half the SE
            samplers=("COT midpoint-2" "COT-prefix midpoint-2" "COT-prefix-balanced midpoint-2")
            joins=(switch prefix) ;;
  pointmaze) OUT=runs/realtime/pointmaze-medium-prefix; models=(cot cotp cotpb dp dpp)
             task=pointmaze-medium; stem=realtime_pointmaze-medium-prefix; episodes=20
             delays=(--delays 0 1 2 4 6 8); joins=(switch rtc best_of_n bid prefix)
             samplers=("COT midpoint-2" "COT-prefix midpoint-2" "COT-prefix-balanced midpoint-2"
                       "COT euler-1" "COT-prefix euler-1" "DP ddim-20" "DP-prefix ddim-20")
             common=(--task pointmaze-medium --method cot --policy UnetPolicy --preset small
                     --batch-size 64 --steps 4000 --eval-episodes 0 --no-progress
                     --checkpoint-every 1000) ;;
  *) echo "usage: $0 [uniform|balanced|pointmaze]" >&2; exit 2 ;;
esac
mkdir -p "$OUT"
# The demos first, once: runs started side by side must not both collect.
if [ "$task" = pusht ]; then
  python -c "from cot_gym.train import ensure_dataset; ensure_dataset('pusht', 'keypoints', episodes=200)"
else
  python -c "from cot_gym.train import ensure_dataset; ensure_dataset('$task', 'state')"
fi
for name in "${models[@]}"; do
  [ -f "$OUT/$name-s0/model.zip" ] && continue
  extra=()
  [ "$name" = cotp ] && extra=(--prefix-rows 9 --prefix-weighting uniform)
  [ "$name" = cotpb ] && extra=(--prefix-rows 9 --prefix-weighting balanced)
  [ "$name" = dp ] && extra=(--method dp)
  [ "$name" = dpp ] && extra=(--method dp --prefix-rows 9 --prefix-weighting uniform)
  latest=$(ls -v "$OUT/$name-s0"/checkpoints/model_*_steps.zip 2>/dev/null | tail -1 || true)
  if [ -n "$latest" ]; then  # a stopped run continues from its last checkpoint
    cot-gym train --resume "$latest" --eval-episodes 0 --no-progress >> "$OUT/$name.log" 2>&1 &
  else
    cot-gym train "${common[@]}" "${extra[@]}" --out "$OUT/$name-s0" > "$OUT/$name.log" 2>&1 &
  fi
done
wait
python benchmarks/realtime.py --task "$task" --models "$OUT" --episodes "$episodes" --no-sizes \
  --cache "$OUT/cache.jsonl" --stem "$stem" --samplers "${samplers[@]}" --joins "${joins[@]}" \
  "${delays[@]}"
