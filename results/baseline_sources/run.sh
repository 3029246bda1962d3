#!/bin/bash
# The fine-tune baselines' sources, reproducibly. For each method and robot: train
# (spec `baseline-sources`, local scale: 1M steps, seed 1, 16 envs; resumable, so rerun
# after a stop), then export the finished run into the zoo as ROBOT-METHOD.
# Usage: bash results/baseline_sources/run.sh [METHOD [ROBOT...]]
#        (default: nervenet and snowflake, each on Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
# Two copies with different robots can run side by side (one per core).
set -e
cd "$(dirname "$0")/../.."
OUT=results/experiments/baseline-sources/local
methods=("${1:-nervenet}"); [ $# -eq 0 ] && methods=(nervenet snowflake)
shift || true
robots=("$@"); [ ${#robots[@]} -eq 0 ] && robots=(Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
for method in "${methods[@]}"; do
  for robot in "${robots[@]}"; do
    .venv/bin/turret experiment baseline-sources --scale local --out "$OUT" --workers 1 \
      --methods "$method" --tasks "$robot"
    .venv/bin/python -m turret.experiments.zoo "$OUT/$robot/${method}__s1" "$robot-$method"
  done
done
