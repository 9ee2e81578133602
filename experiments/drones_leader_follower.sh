#!/usr/bin/env bash
# Learning runs on drones/leader_follower with KIN observations and PID actions (4 drones, paper reward),
# MAQC preset (20 envs x 200 steps, in 2 worker processes); MAT with MAPPO's clip and epochs
# (clip / value clip 0.2, 5 epochs; see docs/finetune.md).
# Usage: experiments/drones_leader_follower.sh [STEPS] [SEEDS...]   (defaults: 200000, seeds 0 1 2)
# Prints the zero-action policy's return (the baseline) and each run's `ma2cl eval --json` line.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-200000}; shift || true
SEEDS=${*:-0 1 2}
export OMP_NUM_THREADS=1
MA2CL=${MA2CL:-.venv/bin/ma2cl}
.venv/bin/python experiments/zero_action.py drones/leader_follower --obs kin --act pid --episodes 10
declare -A FLAGS=([mappo]="" [mat]="--clip 0.2 --value-clip 0.2 --epochs 5")
for seed in $SEEDS; do
  for algo in mappo mat; do
    # shellcheck disable=SC2086
    $MA2CL finetune drones/leader_follower --obs kin --act pid --algo $algo ${FLAGS[$algo]} --workers 2 \
      --steps "$STEPS" --seed "$seed" --eval-every 20000 --eval-episodes 5 --no-progress \
      --out "runs/exp/lf-kin-pid-$algo-s$seed" ${RESUME:-}
    $MA2CL eval "runs/exp/lf-kin-pid-$algo-s$seed" --episodes 10 --json
  done
done
