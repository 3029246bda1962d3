#!/bin/bash
# Deterministic returns (mean action, 16 episodes, turret eval's
# default seed) of the 2M target-KL sources (ROBOT-pjl2m-tkl) beside the zoo's other
# sources of the same robots (zero-shot on other robots: results/nervenet_zero_shot/sources.sh).
# Usage: bash results/turret_sources/eval.sh [ZOO_NAME_OR_RUN ...] > results/turret_sources/eval.txt
cd "$(dirname "$0")/../.."
runs=("$@")
if [ ${#runs[@]} -eq 0 ]; then
  for robot in Hopper HalfCheetah Ant; do  # Centipede-6: results/transfer_study/zero_shot_*.txt
    for suffix in -pjl2m-tkl -pjl2m -pjl -mlp -nervenet -snowflake ""; do
      [ -d "turret/zoo/$robot$suffix" ] && runs+=("$robot$suffix")
    done
  done
fi
for run in "${runs[@]}"; do
  echo "# turret eval --run $run --episodes 16"
  nice -n 19 .venv/bin/turret eval --run "$run" --episodes 16 2>&1 | tail -2
done
