#!/usr/bin/env bash
# Regenerate the shipped checkpoints from nothing, with fixed seeds: expert demos, pseudo-traces,
# then the variants (default full and no_trace; VARIANTS="full no_trace text_only vision_only"
# for Table 3's four) trained with the identical recipe and data, then the 50-episode report.
# Each step resumes where an interrupted run stopped. Hours on two CPU cores.
#   bash scripts/reproduce.sh            # PushCube, what ships in checkpoints/pushcube_selfkf (94 demos;
#                                        # checkpoints/pushcube holds the earlier 2,000-step recipe's four)
#   bash scripts/reproduce.sh stackcube  # StackCube (100 demos; scripts/multistage.sh also runs its oracle and random rows)
#   SEEDS="0 1 2" bash scripts/reproduce.sh   # training-seed replicates: runs/<task>/<variant>/seed<N>/,
#                                             # one codec and data for all; the report shows each seed,
#                                             # their mean, range and interval. The first seed ships.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
TASK=${1:-pushcube}
case "$TASK" in
  pushcube) ENV=IVLR-ManiSkill-PushCube-v0; N_DEMOS=${N_DEMOS:-94}; SHIP=checkpoints/pushcube_selfkf ;;
  stackcube) ENV=IVLR-ManiSkill-StackCube-v0; N_DEMOS=${N_DEMOS:-100}; SHIP=checkpoints/stackcube ;;
  *) echo "unknown task '$TASK' (pushcube or stackcube)" >&2; exit 2 ;;
esac
DEMOS=demos/$TASK/${TASK}_64.hdf5
.venv/bin/ivlr-gym collect --env "$ENV" -n "$N_DEMOS" --seed 1 --image-size 64 --out "$DEMOS" --no-progress
.venv/bin/ivlr-gym traces build "$DEMOS"
SEEDS=${SEEDS:-0}               # training seeds, e.g. SEEDS="0 1 2" (or 0,1,2)
SEEDS=${SEEDS// /,}
FIRST_SEED=${SEEDS%%,*}
VARIANTS=${VARIANTS:-full no_trace}
COMPARE=()
for variant in $VARIANTS; do
  .venv/bin/ivlr-gym train --config "configs/${TASK}_tiny.yaml" --set data.demos="$DEMOS" \
    --set model.variant="$variant" --set out_dir="runs/$TASK/$variant" --seeds "$SEEDS" --resume --no-progress
  bash scripts/ship_checkpoint.sh "runs/$TASK/$variant/seed$FIRST_SEED" "$SHIP/$variant"
  COMPARE+=(--checkpoint "runs/$TASK/$variant")  # a replicate folder: one row per variant over all SEEDS
done
.venv/bin/ivlr-gym eval --policy ivlr --checkpoint "$SHIP/full" \
  --checkpoint "$SHIP/no_trace" --episodes 50 --seed 0 --out "runs/$TASK/eval50"
# Table 3 (the variants trained, beside their oracle-trace ceiling) and Table 4 (the stress grid)
# over every training seed
.venv/bin/python examples/compare_baselines.py "${COMPARE[@]}" --episodes 50 --workers 2 --out "runs/$TASK/compare" --no-progress
