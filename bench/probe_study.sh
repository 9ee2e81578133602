#!/usr/bin/env bash
# Probe study (docs/probe.md): 4-drone Flock datasets (KIN and RGB), encoders pretrained with
# ma2cl, major and curl, probed against random-init and raw-observation baselines.
#
#   bench/probe_study.sh [OUT_DIR] [EPISODES] [STEPS] [RGB_STEPS]
#
# Small budgets by default (fits a 2-core machine in about an hour); raise EPISODES and STEPS for
# a real study. Every job takes --seed; results: OUT/probe-{kin,rgb}/probe.{json,md,png}.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/probe_study}
EPISODES=${2:-60}
STEPS=${3:-3000}
RGB_STEPS=${4:-$STEPS}
MA2CL=${MA2CL:-.venv/bin/ma2cl}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$OUT"

for OBS in kin rgb; do
  DATA="$OUT/data-$OBS"
  if [ ! -d "$DATA" ]; then
    "$MA2CL" collect drones/flock --obs "$OBS" --agents 4 --policy scripted --episodes "$EPISODES" \
      --seed 0 --out "$DATA"
  fi
  if [ "$OBS" = kin ]; then ENC=mat; N=$STEPS; else ENC=cnn; N=$RGB_STEPS; fi
  RUNS=()
  for OBJ in ma2cl major curl; do
    RUN="$OUT/$OBJ-$OBS"
    if [ ! -e "$RUN/checkpoints/last" ]; then
      "$MA2CL" pretrain "$DATA" --objective "$OBJ" --encoder "$ENC" --steps "$N" --batch 128 \
        --seed 0 --val-every 500 --out "$RUN" --no-progress
    fi
    RUNS+=("$RUN")
  done
  "$MA2CL" probe "${RUNS[@]}" --data "$DATA" --baseline random --baseline raw --out "$OUT/probe-$OBS"
done
