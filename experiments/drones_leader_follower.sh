#!/usr/bin/env bash
# Learning runs on drones/leader_follower with KIN observations and PID actions (4 drones, paper reward),
# MAQC preset (20 envs x 200 steps, in 2 worker processes).
# Usage: experiments/drones_leader_follower.sh [STEPS] [SEEDS...]   (defaults: 200000, seeds 0 1 2)
# Prints the zero-action policy's return (the baseline) and each run's `ma2cl eval --json` line.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-200000}; shift || true
SEEDS=${*:-0 1 2}
export OMP_NUM_THREADS=1
MA2CL=${MA2CL:-.venv/bin/ma2cl}
.venv/bin/python experiments/zero_action.py drones/leader_follower --obs kin --act pid --episodes 10
# Variants: mappo (preset), mat (MAPPO's clip 0.2 and 5 epochs), mat-paper (the MAQC MAT preset as is:
# clip 0.05, 10 epochs of one minibatch). RUNS="mappo mat" picks some.
declare -A FLAGS=([mappo]="--algo mappo" [mat]="--algo mat --clip 0.2 --value-clip 0.2 --epochs 5" [mat-paper]="--algo mat")
for seed in $SEEDS; do
  for variant in ${RUNS:-mappo mat mat-paper}; do
    # shellcheck disable=SC2086
    $MA2CL finetune drones/leader_follower --obs kin --act pid ${FLAGS[$variant]} --workers 2 \
      --steps "$STEPS" --seed "$seed" --eval-every 20000 --eval-episodes 5 --no-progress \
      --out "runs/exp/lf-kin-pid-$variant-s$seed" ${RESUME:-}
    $MA2CL eval "runs/exp/lf-kin-pid-$variant-s$seed" --episodes 10 --json
  done
done
