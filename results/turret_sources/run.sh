#!/bin/bash
# Issue 17: the default transfer's local per-joint-head sources at SPEC's 2M steps, reproducibly. For
# each robot: train (spec `turret-sources`, local scale: 2M steps, seed 1, 16 envs;
# resumable, so rerun after a stop), then export the finished run into the zoo as
# ROBOT-pjl2m. Usage: bash results/turret_sources/run.sh [ROBOT...]
#        (default: Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
# Two copies with different robots can run side by side (one per core).
set -e
cd "$(dirname "$0")/../.."
OUT=results/experiments/turret-sources/local
robots=("$@"); [ ${#robots[@]} -eq 0 ] && robots=(Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
for robot in "${robots[@]}"; do
  .venv/bin/turret experiment turret-sources --scale local --out "$OUT" --workers 1 --tasks "$robot"
  .venv/bin/python -m turret.experiments.zoo "$OUT/$robot/turret__s1" "$robot-pjl2m"
done
