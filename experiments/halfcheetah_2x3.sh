#!/usr/bin/env bash
# Learning runs on mamujoco/HalfCheetah-2x3: MA-MuJoCo preset with 20 envs x 200 steps (the same batch of
# 4000 as the preset's 40 x 100; half the worker processes, which fits the memory of a small machine).
# Usage: experiments/halfcheetah_2x3.sh [STEPS] [SEEDS...]   (defaults: 1000000, seed 0)
# Each run writes runs/exp/cheetah2x3-<algo>-s<seed>/ ; the summary line is `ma2cl eval ... --json`.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1000000}; shift || true
SEEDS=${*:-0}
export OMP_NUM_THREADS=1
MA2CL=${MA2CL:-.venv/bin/ma2cl}
for seed in $SEEDS; do
  # MAPPO: the paper's MA-MuJoCo preset except the actor learning rate (5e-4 instead of 5e-3, see docs/finetune.md)
  $MA2CL finetune mamujoco/HalfCheetah-2x3 --algo mappo --lr 5e-4 --envs 20 --rollout 200 --steps "$STEPS" --seed "$seed" \
    --eval-every 50000 --eval-episodes 5 --no-progress --out "runs/exp/cheetah2x3-mappo-s$seed" ${RESUME:-}
  # MAT: the paper's MA-MuJoCo preset as is
  $MA2CL finetune mamujoco/HalfCheetah-2x3 --algo mat --envs 20 --rollout 200 --steps "$STEPS" --seed "$seed" \
    --eval-every 50000 --eval-episodes 5 --no-progress --out "runs/exp/cheetah2x3-mat-s$seed" ${RESUME:-}
done
for run in runs/exp/cheetah2x3-*; do $MA2CL eval "$run" --episodes 10 --json; done
