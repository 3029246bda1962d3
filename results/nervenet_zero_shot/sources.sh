#!/bin/bash
# Zero-shot size transfer of the zoo's 1M-step graph sources (`baseline-sources`):
# each drives Centipede-6, -8 and -12 with its own weights (`NerveNetPolicy.for_morphology`),
# mean action, 16 episodes, eval seed 12345; on Centipede-8 also with sampled actions (as a
# jumpstart samples them). NerveNet's paper: Centipede-6 -> 8 scores 1674.9.
# TURRET's per-joint Centipede-6-pj reads any Centipede too: pass it as a name to compare.
# Usage: bash results/nervenet_zero_shot/sources.sh [ZOO_NAME...]
#        (default Centipede-6-nervenet Centipede-6-snowflake)
cd "$(dirname "$0")/../.."
names=("$@"); [ ${#names[@]} -eq 0 ] && names=(Centipede-6-nervenet Centipede-6-snowflake)
for name in "${names[@]}"; do
  for env in Centipede-6 Centipede-8 Centipede-12; do
    echo "== $name on $env"
    nice -n 19 .venv/bin/turret eval --run "$name" --env "$env" --episodes 16 2>&1 | tail -n 2
  done
  echo "== $name on Centipede-8, sampled actions"
  nice -n 19 .venv/bin/turret eval --run "$name" --env Centipede-8 --episodes 16 --stochastic 2>&1 | tail -n 2
done
