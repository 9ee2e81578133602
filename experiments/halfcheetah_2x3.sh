#!/usr/bin/env bash
# Learning runs on mamujoco/HalfCheetah-2x3 with the MA-MuJoCo preset's batch (40 envs x 100 steps, in 2
# worker processes) and the PPO settings that learn within 1M steps (see docs/finetune.md).
# Usage: experiments/halfcheetah_2x3.sh [STEPS] [SEEDS...]   (defaults: 1000000, seeds 0 1 2)
#        ALGOS="mappo" experiments/halfcheetah_2x3.sh ...     (default: mappo mat)
# Each run writes runs/exp/cheetah2x3-<algo>-s<seed>/ ; the summary line is `ma2cl eval ... --json`.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1000000}; shift || true
SEEDS=${*:-0 1 2}
ALGOS=${ALGOS:-mappo mat}
export OMP_NUM_THREADS=1
MA2CL=${MA2CL:-.venv/bin/ma2cl}
# MAPPO: actor lr 5e-4 (the MA-MuJoCo preset's since it was corrected; it was 5e-3). The runs in docs/finetune.md
# predate --ratio and --value-norm-update and used critic lr 5e-3: see there for the flags that repeat them.
# MAT: the preset except clip / value clip 0.2, lr 5e-4 and 5 epochs (MAPPO's PPO settings); the
# preset's clip 0.05 and lr 5e-5 are the paper's values for 10M-step runs and barely move in 1M.
declare -A FLAGS=([mappo]="--lr 5e-4" [mat]="--clip 0.2 --value-clip 0.2 --lr 5e-4 --epochs 5")
for algo in $ALGOS; do
  for seed in $SEEDS; do
    # shellcheck disable=SC2086
    $MA2CL finetune mamujoco/HalfCheetah-2x3 --algo "$algo" ${FLAGS[$algo]} --workers 2 --steps "$STEPS" \
      --seed "$seed" --eval-every 50000 --eval-episodes 5 --no-progress --out "runs/exp/cheetah2x3-$algo-s$seed" \
      ${RESUME:-}
  done
done
for algo in $ALGOS; do
  for seed in $SEEDS; do $MA2CL eval "runs/exp/cheetah2x3-$algo-s$seed" --episodes 10 --json; done
done
