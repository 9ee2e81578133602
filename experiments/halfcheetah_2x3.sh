#!/usr/bin/env bash
# Learning runs on mamujoco/HalfCheetah-2x3 with the MA-MuJoCo preset's batch (40 envs x 100 steps, in 2
# worker processes). Resumable: a run directory that exists is continued with --resume (a finished run
# returns at once), so rerunning the script after an interruption completes what is missing.
# Usage: experiments/halfcheetah_2x3.sh [STEPS] [SEEDS...]   (defaults: 1000000, seeds 0 1 2)
#        VARIANTS="mat mat-paper" experiments/halfcheetah_2x3.sh ...   (default: mappo mat mat-paper)
#        BATCH=1 ... : the seeds of a variant train in one process (`--seeds`, finetune/batch.py; the same
#        runs within rounding) into runs/exp/cheetah2x3-<variant>/seed-<seed>/.
# Each run writes runs/exp/cheetah2x3-<variant>-s<seed>/ ; the summary line is `ma2cl eval ... --json`.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1000000}; shift || true
SEEDS=${*:-0 1 2}
VARIANTS=${VARIANTS:-mappo mat mat-paper}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
MA2CL=${MA2CL:-.venv/bin/ma2cl}
# mappo: the MA-MuJoCo MAPPO preset (actor lr 5e-4, as the reference).
# mat: the preset except clip / value clip 0.2, lr 5e-4 and 5 epochs (MAPPO's PPO settings).
# mat-paper: the MAT preset as is (the paper's clip 0.05, value clip 0.05, lr 5e-5, 10 epochs).
declare -A FLAGS=([mappo]="--algo mappo" [mat]="--algo mat --clip 0.2 --value-clip 0.2 --lr 5e-4 --epochs 5"
  [mat-paper]="--algo mat")
run_dir() { if [ "${BATCH:-0}" = 1 ]; then echo "runs/exp/cheetah2x3-$1/seed-$2"; else echo "runs/exp/cheetah2x3-$1-s$2"; fi; }
for variant in $VARIANTS; do
  if [ "${BATCH:-0}" = 1 ]; then
    out="runs/exp/cheetah2x3-$variant"
    resume=""; [ -f "$out/seed-${SEEDS%% *}/config.json" ] && resume="--resume"
    # shellcheck disable=SC2086
    $MA2CL finetune mamujoco/HalfCheetah-2x3 ${FLAGS[$variant]} --workers 2 --steps "$STEPS" \
      --seeds $SEEDS --eval-every 50000 --eval-episodes 5 --no-progress --out "$out" $resume
    continue
  fi
  for seed in $SEEDS; do
    out="runs/exp/cheetah2x3-$variant-s$seed"
    resume=""; [ -f "$out/config.json" ] && resume="--resume"
    # shellcheck disable=SC2086
    $MA2CL finetune mamujoco/HalfCheetah-2x3 ${FLAGS[$variant]} --workers 2 --steps "$STEPS" \
      --seed "$seed" --eval-every 50000 --eval-episodes 5 --no-progress --out "$out" $resume
  done
done
for variant in $VARIANTS; do
  for seed in $SEEDS; do $MA2CL eval "$(run_dir "$variant" "$seed")" --episodes 10 --json; done
done
