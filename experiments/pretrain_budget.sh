#!/usr/bin/env bash
# The pretraining budget of the studies (experiments/studies/*.toml), from measurement: MA2CL and MAJOR
# pretrained on a task's random-tier dataset with validation every VAL_EVERY updates, to see where the
# validation loss and retrieval accuracy flatten. Resumable: a finished run returns at once, an interrupted
# one continues.
# Usage: TASK=flock|cheetah6x1 experiments/pretrain_budget.sh [STEPS] [RUNS...]
#        (defaults: TASK=flock, 3000 updates, runs ma2cl-mlp ma2cl-mat major-mlp; a run is OBJECTIVE-ENCODER)
#        EXTRA="--loss.negatives batch" TAG=-batchneg ...: extra pretrain flags, runs named RUN$TAG.
# Writes runs/budget/TASK/, then experiments/pretrain_budget.py writes experiments/results/pretrain-budget-TASK.json
# and docs/img/pretrain-budget-TASK.png.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-flock}
STEPS=${1:-3000}; shift || true
RUNS=${*:-ma2cl-mlp ma2cl-mat major-mlp}
VAL_EVERY=${VAL_EVERY:-250}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
MA2CL=${MA2CL:-.venv/bin/ma2cl}
OUT=runs/budget/$TASK
DATA=$OUT/random
# The study's random tier ([collect.random] of experiments/studies/flock.toml and cheetah6x1.toml).
case $TASK in
  flock) COLLECT=(drones/flock --obs kin --act pid --agents 4 --policy random --episodes 200) ;;
  cheetah6x1) COLLECT=(mamujoco/HalfCheetah-6x1 --policy random --episodes 100) ;;
  *) echo "TASK=$TASK: expected flock or cheetah6x1" >&2; exit 2 ;;
esac
resume=""; [ -f "$DATA/manifest.json" ] && resume="--resume"
# shellcheck disable=SC2086
$MA2CL collect "${COLLECT[@]}" --workers 1 --no-progress --seed 0 --out "$DATA" $resume
TAG=${TAG:-}
for run in $RUNS; do
  out="$OUT/$run$TAG"
  resume=""; [ -f "$out/config.json" ] && resume="--resume"
  # shellcheck disable=SC2086
  $MA2CL pretrain "$DATA" --objective "${run%-*}" --encoder "${run#*-}" --steps "$STEPS" --batch 128 \
    --val-every "$VAL_EVERY" --val-batches 8 --checkpoint-every 1000 --no-progress --no-tensorboard --seed 0 \
    --out "$out" ${EXTRA:-} $resume
done
runs=(); for run in $OUT/*/; do [ -f "$run/config.json" ] && runs+=("${run%/}"); done
.venv/bin/python experiments/pretrain_budget.py "${runs[@]}" --title "$TASK, random tier" \
  --json "experiments/results/pretrain-budget-$TASK.json" --plot "docs/img/pretrain-budget-$TASK.png"
