#!/bin/bash
# SWAT's first PPO updates on Centipede-4 at three step settings, 4 seeds each (2026-12-16):
# two updates of 2048 steps with 16 envs, as in the `baselines` grid; prints each update's
# approx. KL and clip fraction from metrics.csv. About 10 min on one core.
# Run from the repository root: bash results/swat_step/first_update.sh > results/swat_step/first_update.txt
OUT=${OUT:-runs/swat_first_update}
for v in "PPO lr 3e-4:" "lr 1e-4:--ppo.learning-rate 1e-4" "minibatch 256:--ppo.num-minibatches 8"; do
  name=${v%%:*}; opts=${v#*:}
  for s in 1 2 3 4; do
    d=$OUT/${name// /_}-$s; rm -rf "$d"
    .venv/bin/turret train --env Centipede-4 --method swat --total-timesteps 4096 --num-envs 16 \
      --seed $s --run-dir "$d" $opts > /dev/null 2>&1
    .venv/bin/python -c "
import sys
from turret.analysis.metrics import read_curve
kl = ', '.join(f'{x:.3f}' for x in read_curve(sys.argv[1], 'losses/approx_kl')[1])
cf = ', '.join(f'{x:.2f}' for x in read_curve(sys.argv[1], 'losses/clipfrac')[1])
print(f'{sys.argv[2]:18s} seed {sys.argv[3]}: approx KL {kl}; clip fraction {cf}')" "$d" "$name" $s
  done
done
