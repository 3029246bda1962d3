#!/bin/bash
# Issue 17: the default transfer's local per-joint-head sources at SPEC's 2M steps, reproducibly. For
# each robot: train (spec `turret-sources`, local scale: 2M steps, seed 1, 16 envs;
# resumable, so rerun after a stop), then export the finished run into the zoo as
# ROBOT-pjl2m (method `turret`, PPO's annealed rate) or ROBOT-pjl2m-akl (method
# `turret-akl`, PPO's KL-adaptive rate; -lr1e4 / -tkl likewise).
# Usage: [METHOD=turret|turret-akl|turret-lr1e4|turret-tkl] bash results/turret_sources/run.sh [ROBOT...]
#        (default: METHOD=turret; Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
# Two copies with different robots can run side by side (one per core).
set -e
cd "$(dirname "$0")/../.."
OUT=results/experiments/turret-sources/local
METHOD=${METHOD:-turret}
case "$METHOD" in
  turret) suffix=pjl2m ;;
  turret-akl) suffix=pjl2m-akl ;;
  turret-lr1e4) suffix=pjl2m-lr1e4 ;;
  turret-tkl) suffix=pjl2m-tkl ;;
  *) echo "METHOD must be turret, turret-akl, turret-lr1e4 or turret-tkl, got '$METHOD'" >&2; exit 2 ;;
esac
robots=("$@"); [ ${#robots[@]} -eq 0 ] && robots=(Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
for robot in "${robots[@]}"; do
  .venv/bin/turret experiment turret-sources --scale local --out "$OUT" --workers 1 \
    --tasks "$robot" --methods "$METHOD"
  .venv/bin/python -m turret.experiments.zoo "$OUT/$robot/${METHOD}__s1" "$robot-$suffix"
done
