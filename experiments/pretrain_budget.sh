#!/usr/bin/env bash
# The pretraining budget of the studies (experiments/studies/*.toml), from measurement: MA2CL (and MAJOR)
# pretrained on a 4-drone Flock dataset with validation every VAL_EVERY updates, until the validation loss
# and retrieval accuracy flatten. Resumable: a finished run returns at once, an interrupted one continues.
# Usage: experiments/pretrain_budget.sh [STEPS] [RUNS...]   (defaults: 10000, ma2cl-mlp ma2cl-mat)
#        RUNS are OBJECTIVE-ENCODER pairs, e.g. major-mlp. Writes runs/budget/, then
#        experiments/pretrain_budget.py writes experiments/results/pretrain-budget-flock.json and
#        docs/img/pretrain-budget-flock.png.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-10000}; shift || true
RUNS=${*:-ma2cl-mlp ma2cl-mat}
VAL_EVERY=${VAL_EVERY:-250}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
MA2CL=${MA2CL:-.venv/bin/ma2cl}
DATA=runs/budget/flock-random
# The study's random tier (experiments/studies/flock.toml [collect.random]).
[ -f "$DATA/manifest.json" ] && resume="--resume" || resume=""
# shellcheck disable=SC2086
$MA2CL collect drones/flock --obs kin --act pid --agents 4 --policy random --episodes 200 --workers 1 \
  --no-progress --seed 0 --out "$DATA" $resume
for run in $RUNS; do
  out="runs/budget/$run"
  resume=""; [ -f "$out/config.json" ] && resume="--resume"
  # shellcheck disable=SC2086
  $MA2CL pretrain "$DATA" --objective "${run%-*}" --encoder "${run#*-}" --steps "$STEPS" --batch 128 \
    --val-every "$VAL_EVERY" --val-batches 8 --checkpoint-every 1000 --no-progress --no-tensorboard --seed 0 \
    --out "$out" $resume
done
.venv/bin/python experiments/pretrain_budget.py runs/budget/ma2cl-* runs/budget/major-* \
  --json experiments/results/pretrain-budget-flock.json --plot docs/img/pretrain-budget-flock.png
