#!/usr/bin/env bash
# Issue 18's PushCube experiment, end to end and resumable: does a policy trained with its own
# sampled keyframes in the action rows (self_keyframes) act as well on its own trace as on the
# scripted expert's (oracle) trace, and at least as well as its no-trace twin? Every variant is
# trained for each seed of SEEDS on the same demos and codec; each checkpoint is evaluated on
# the same EPISODES episodes (seed 0, never used in training), the full ones on their own trace
# (scored against the oracle's) and on the oracle trace; the expert and random give the ceiling
# and floor on those episodes. Hours on two cores; each step resumes where it stopped.
# Two of item 4's switches ride on the same recipe, seeds, demos and codec (SWITCHES=0 skips them):
# (a) trace noise at the sampled keyframes' measured error, (c) heavier keyframe dropout.
#   bash scripts/gap_experiment.sh                      # 3 seeds, 600 steps, 30 episodes (oracle: 20)
#   SEEDS=0 STEPS=300 EPISODES=5 SWITCHES=0 bash scripts/gap_experiment.sh
# The committed tables (docs/results.md) were measured on ManiSkill's exact frames; demos and
# episodes now draw the wrist-camera housing decimated by default (docs/suites.md), a few pixels
# apart, so a fresh run reproduces them within their intervals, not bit for bit.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/pushcube_gap_data.sh
SEEDS=${SEEDS:-0,1,2}
STEPS=${STEPS:-600}
EPISODES=${EPISODES:-30}
ORACLE_EPISODES=${ORACLE_EPISODES:-20}
SWITCHES=${SWITCHES:-1}
OUT=${OUT:-runs/gap}
mkdir -p "$OUT"
SELF_KF=(--set self_keyframes.fraction=0.5 --set self_keyframes.start=250 --set self_keyframes.every=150)
# (a) σ ~ U(0, 1.2) on half the keyframes: E[σ²] = 0.48, the latent MSE of the keyframes the
# 600-step models sample (0.54-0.69), against 0.08 at the default 0.5
NOISE=(--set augment.trace_noise_std=1.2)
# (c) a masked row (half of them) drops each keyframe with 0.8 instead of 0.3: 40 % of the
# action rows' keyframes gone instead of 15 %, the captions masked as before
KFDROP=(--set augment.keyframe_mask_rate=0.8)

train() {  # variant, out folder, extra overrides...
  local variant=$1 out=$2; shift 2
  $BIN/ivlr-gym train --config configs/pushcube_tiny.yaml --set data.demos="$DEMOS" \
    --set model.variant="$variant" --set out_dir="$out" --set max_steps="$STEPS" --set save_every=100 \
    --set eval.env=null --set loss.flow=0.1 --set model.overrides.keyframe_residual=false \
    --seeds "$SEEDS" --resume --no-progress "$@"  # the 600-step recipe: L_flow 0.1, keyframes drawn whole
}
# Two lanes, one per core. The first run fits the codec and caches the latents; the second lane
# starts once they exist. Each switch trains after its lane's baseline.
(
  train full "$OUT/full_selfkf" "${SELF_KF[@]}" > "$OUT.full_selfkf.log" 2>&1
  [ "$SWITCHES" = 0 ] || train full "$OUT/full_selfkf_noise" "${SELF_KF[@]}" "${NOISE[@]}" > "$OUT.full_selfkf_noise.log" 2>&1
) &
first=$!
wait_for_codec "$OUT/full_selfkf/seed*/setup.json" $first
train no_trace "$OUT/no_trace" > "$OUT.no_trace.log" 2>&1
[ "$SWITCHES" = 0 ] || train full "$OUT/full_selfkf_kfdrop" "${SELF_KF[@]}" "${KFDROP[@]}" > "$OUT.full_selfkf_kfdrop.log" 2>&1
wait $first

SWITCH_ROWS=()
[ "$SWITCHES" = 0 ] || SWITCH_ROWS=(--checkpoint "$OUT/full_selfkf_noise" --checkpoint "$OUT/full_selfkf_kfdrop")
# One grid: the shipped checkpoints (the earlier recipe, one seed) first, so their cells keep
# their folders; then each replicate folder as one row group; expert and random rows; the base
# protocol and the oracle-trace ceiling; Table 3 carries both columns.
$BIN/python examples/compare_baselines.py --checkpoint checkpoints/pushcube/full --checkpoint checkpoints/pushcube/no_trace \
  --checkpoint "$OUT/full_selfkf" --checkpoint "$OUT/no_trace" "${SWITCH_ROWS[@]}" --env-kwarg image_size=64 \
  --settings base,oracle_trace --episodes "$EPISODES" --oracle-episodes "$ORACLE_EPISODES" --out "$OUT/compare" --no-progress
