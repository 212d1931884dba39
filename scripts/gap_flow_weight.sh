#!/usr/bin/env bash
# Issue 18, PushCube: the planner's keyframes carry almost nothing of the scene (blurred, the
# target misplaced), and the expert's trace helps only through its keyframes. Is the flow loss's
# weight (0.1, the paper's Appendix B scale for fine-tuning a pretrained generator) what keeps a
# from-scratch planner from learning them? Three variants for each seed of SEEDS, on the same 94
# demos and codec, STEPS steps, the last checkpoint:
#   full_selfkf        the 600-step recipe's settings (configs/pushcube_tiny.yaml then), L_flow 0.1
#   full_selfkf_flow1  the same with loss.flow=1.0 (what configs/pushcube_tiny.yaml became)
#   no_trace           its no-trace twin (it has no flow loss: the weight does not touch it)
# Every full checkpoint acts on its own trace on the 30 seed-0 episodes (scored against the
# expert's) and on the expert's oracle trace on the first 20; no_trace on the 30. Resumable.
#   bash scripts/gap_flow_weight.sh                 # 3 seeds, 1000 steps: hours on two cores
#   SEEDS=0 STEPS=300 EPISODES=4 ORACLE_EPISODES=2 bash scripts/gap_flow_weight.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/pushcube_gap_data.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
SEEDS=${SEEDS:-0,1,2}
STEPS=${STEPS:-1000}
EPISODES=${EPISODES:-30}
ORACLE_EPISODES=${ORACLE_EPISODES:-20}
OUT=${OUT:-runs/gap1000}
EVAL=${EVAL:-${OUT}_eval}
mkdir -p "$OUT" "$EVAL"

SELF_KF=(--set self_keyframes.fraction=0.5 --set self_keyframes.start=250 --set self_keyframes.every=150)
train() {  # variant folder, model variant, extra overrides...
  local name=$1 variant=$2; shift 2
  $BIN/ivlr-gym train --config configs/pushcube_tiny.yaml --set data.demos="$DEMOS" --set model.variant="$variant" \
    --set out_dir="$OUT/$name" --set max_steps="$STEPS" --set save_every=100 --set eval.env=null \
    --set data.codec_seed=0 --set model.overrides.keyframe_residual=false --seeds "$SEEDS" --resume --no-progress "$@" \
    > "$OUT.$name.log" 2>&1
}
# Two lanes, one per core; the second starts once the first has fitted the codec and cached the latents.
train full_selfkf full "${SELF_KF[@]}" --set loss.flow=0.1 &
first=$!
wait_for_codec "$OUT/full_selfkf/seed*/setup.json" $first
train full_selfkf_flow1 full "${SELF_KF[@]}" --set loss.flow=1.0
wait $first
train no_trace no_trace

cell() {  # run folder, result folder, eval flags...
  local ck=$1 out=$2; shift 2
  $BIN/ivlr-gym eval --checkpoint "$ck" --env-kwarg image_size=64 --seed 0 --workers 2 --no-progress --out "$out" "$@" \
    > "$out.log" 2>&1
}
IFS=, read -ra seeds <<< "$SEEDS"
for s in "${seeds[@]}"; do
  cell "$OUT/no_trace/seed$s" "$EVAL/no_trace_s${s}_own" --episodes "$EPISODES"
  for v in full_selfkf full_selfkf_flow1; do
    cell "$OUT/$v/seed$s" "$EVAL/${v}_s${s}_own" --episodes "$EPISODES" --trace self+oracle
    cell "$OUT/$v/seed$s" "$EVAL/${v}_s${s}_oracle" --episodes "$ORACLE_EPISODES" --trace oracle
  done
done
# Each variant's cells over the seeds: every seed, the mean [bootstrap over seeds and episodes], pooled [Wilson].
for row in no_trace_own full_selfkf_own full_selfkf_oracle full_selfkf_flow1_own full_selfkf_flow1_oracle; do
  folders=()
  for s in "${seeds[@]}"; do folders+=("$EVAL/${row%_*}_s${s}_${row##*_}"); done
  echo "== $row"
  if [ ${#seeds[@]} -ge 2 ]; then $BIN/ivlr-gym replicates --seeds "$SEEDS" "${folders[@]}"
  else tail -n 1 "${folders[0]}.log"; fi  # one seed: its cell's own table row
done
