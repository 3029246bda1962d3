#!/bin/bash
# The default transfer's local per-joint-head sources at 2M steps, reproducibly. For
# each robot: train (spec `turret-sources`, local scale: 2M steps, seed 1, 16 envs;
# resumable, so rerun after a stop), then export the finished run into the zoo as
# ROBOT-pjl2m (method `turret`, PPO's annealed rate) or ROBOT-pjl2m-SUFFIX for the spec's
# method turret-SUFFIX (turret-akl: PPO's KL-adaptive rate; -lr1e4, -tkl likewise), and
# ROBOT-pjl3m-tkl for turret-tkl-3m (the same for 3M steps: Centipede-4's, 2026-12-18);
# `turret experiment` rejects a METHOD the spec lacks and lists those it has. SEED=N (default
# 1, the spec's one seed) trains seed N instead and names the entry ROBOT-pjl2m-SUFFIX-sN.
# Usage: [METHOD=turret|turret-akl|turret-lr1e4|turret-tkl|turret-tkl-3m] [SEED=N] bash results/turret_sources/run.sh [ROBOT...]
#        (default: METHOD=turret; Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
# Two copies with different robots can run side by side (one per core).
set -e
cd "$(dirname "$0")/../.."
OUT=results/experiments/turret-sources/local
METHOD=${METHOD:-turret}
SEED=${SEED:-1}
suffix=pjl2m${METHOD#turret}  # turret -> pjl2m, turret-tkl -> pjl2m-tkl
[[ $METHOD == *-3m ]] && { base=${METHOD%-3m}; suffix=pjl3m${base#turret}; }  # -> pjl3m-tkl
[ "$SEED" = 1 ] || suffix=$suffix-s$SEED
robots=("$@"); [ ${#robots[@]} -eq 0 ] && robots=(Centipede-6 Centipede-4 Hopper HalfCheetah Ant)
for robot in "${robots[@]}"; do
  .venv/bin/turret experiment turret-sources --scale local --out "$OUT" --workers 1 \
    --tasks "$robot" --methods "$METHOD" --seeds "$SEED"
  .venv/bin/python -m turret.experiments.zoo "$OUT/$robot/${METHOD}__s$SEED" "$robot-$suffix"
done
