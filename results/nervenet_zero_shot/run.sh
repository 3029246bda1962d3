#!/bin/bash
# NerveNet's size transfer, zero-shot. Each Centipede-4 NerveNet of the
# `baselines` grid (300k steps) drives Centipede-4, -6 and -8 with the same weights
# (`NerveNetPolicy.for_morphology`), mean action, 16 episodes, eval seed 12345.
# Usage: bash results/nervenet_zero_shot/run.sh [SEED...]   (default 1 2 3)
cd "$(dirname "$0")/../.."
D=results/experiments/baselines/local/Centipede-4
seeds=("$@"); [ ${#seeds[@]} -eq 0 ] && seeds=(1 2 3)
for s in "${seeds[@]}"; do
  for env in Centipede-4 Centipede-6 Centipede-8; do
    echo "== nervenet__s$s on $env"
    nice -n 19 .venv/bin/turret eval --run "$D/nervenet__s$s" --env "$env" --episodes 16 2>&1 | tail -n 2
  done
done
