#!/usr/bin/env bash
# Issue 18, PushCube: the 1,000-step recipe's keyframes still fit any episode about as well as
# their own (episode specificity: own 0.265, others 0.345, the expert's between themselves 0.408):
# a planner drawing the whole image from noise puts the target near the centre whatever the
# scene. With model.overrides.keyframe_residual the flow head draws each keyframe as an offset
# from o_0's latent, so the scene comes from the observation. This trains that variant of
# configs/pushcube_tiny.yaml (everything else as shipped: 1,000 steps, L_flow 1.0,
# self_keyframes) for each seed of SEEDS on the same 94 demos and codec as scripts/gap_flow_weight.sh,
# one seed per core, and evaluates every seed's last checkpoint: its own trace on the 30 seed-0
# episodes (scored against the expert's), the expert's trace on the first 20, and the episode
# specificity of its traces on the first 10. Its baseline rows are gap_flow_weight.sh's
# full_selfkf_flow1 and no_trace (same folders, same episodes). Resumable.
#   bash scripts/gap_residual.sh                    # 3 seeds: ~60-80 min on two cores
#   SEEDS=0 STEPS=300 EPISODES=4 ORACLE_EPISODES=2 SCORE_EPISODES=2 bash scripts/gap_residual.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/pushcube_gap_data.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
SEEDS=${SEEDS:-0,1,2}
STEPS=${STEPS:-1000}
EPISODES=${EPISODES:-30}
ORACLE_EPISODES=${ORACLE_EPISODES:-20}
SCORE_EPISODES=${SCORE_EPISODES:-10}
OUT=${OUT:-runs/gap1000}
EVAL=${EVAL:-${OUT}_eval}
NAME=full_residual
mkdir -p "$OUT" "$EVAL"

one_seed() {  # train one seed, then its three cells (one core each)
  local s=$1 run="$OUT/$NAME/seed$1" cell="$EVAL/${NAME}_s$1"
  $BIN/ivlr-gym train --config configs/pushcube_tiny.yaml --set data.demos="$DEMOS" --set out_dir="$OUT/$NAME" \
    --set max_steps="$STEPS" --set save_every=100 --set eval.env=null --set data.codec_seed=0 --set loss.flow=1.0 \
    --set self_keyframes.fraction=0.5 --set self_keyframes.start=250 --set self_keyframes.every=150 \
    --set model.overrides.keyframe_residual=true --seeds "$s" --resume --no-progress > "$OUT.$NAME.s$s.log" 2>&1
  local common=(--checkpoint "$run" --env-kwarg image_size=64 --seed 0 --workers 1 --no-progress)
  $BIN/ivlr-gym eval "${common[@]}" --episodes "$EPISODES" --trace self+oracle --out "${cell}_own" > "${cell}_own.log" 2>&1
  $BIN/ivlr-gym eval "${common[@]}" --episodes "$ORACLE_EPISODES" --trace oracle --out "${cell}_oracle" \
    > "${cell}_oracle.log" 2>&1
  $BIN/ivlr-gym traces score --checkpoint "$run" --env-kwarg image_size=64 --seed 0 --episodes "$SCORE_EPISODES" \
    --json "${cell}_score.json" --no-progress > "${cell}_score.log" 2>&1
}
# Two lanes, one per core, taking the seeds in turn; the second starts once the first has fitted
# the codec and cached the latents.
IFS=, read -ra seeds <<< "$SEEDS"
lane() { local i; for ((i = $1; i < ${#seeds[@]}; i += 2)); do one_seed "${seeds[i]}"; done; }
lane 0 &
first=$!
wait_for_codec "$OUT/$NAME/seed${seeds[0]}/setup.json" $first
lane 1
wait $first

# Each row over the seeds: every seed, the mean [bootstrap over seeds and episodes], pooled [Wilson].
for row in "${NAME}_own" "${NAME}_oracle" full_selfkf_flow1_own full_selfkf_flow1_oracle no_trace_own; do
  folders=() present=()
  for s in "${seeds[@]}"; do
    f="$EVAL/${row%_*}_s${s}_${row##*_}"
    if [ -d "$f" ]; then folders+=("$f"); present+=("$s"); fi
  done
  echo "== $row"
  if [ ${#folders[@]} -ge 2 ]; then $BIN/ivlr-gym replicates --seeds "$(IFS=,; echo "${present[*]}")" "${folders[@]}"
  elif [ ${#folders[@]} -eq 1 ]; then tail -n 1 "${folders[0]}.log"; fi
done
for s in "${seeds[@]}"; do echo "== ${NAME} seed $s: episode specificity"; tail -n 8 "$EVAL/${NAME}_s${s}_score.log"; done
