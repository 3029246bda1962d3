#!/usr/bin/env bash
# The learning check of the speed issue: presets lean and paper, 3 seeds x 300k steps on
# Hopper and Centipede-8 (docs/results.md#learning-check-lean-against-paper).
# Run from the repository root: results/preset_check/run.sh [JOB...]; JOB = ENV:PRESET:SEED.
# Every run resumes where it stopped; finished ones (FINISHED) are skipped. Two shells with
# disjoint JOB lists use the two cores.
set -u
OUT=results/preset_check
jobs=("$@")
if [ ${#jobs[@]} -eq 0 ]; then
  for env in Hopper Centipede-8; do for preset in paper lean; do for seed in 1 2 3; do
    jobs+=("$env:$preset:$seed"); done; done; done
fi
for job in "${jobs[@]}"; do
  IFS=: read -r env preset seed <<< "$job"
  d=$OUT/${env}__${preset}__s$seed
  [ -f "$d/FINISHED" ] && continue
  [ -d "$d" ] && [ ! -f "$d/config.json" ] && rm -rf "$d"  # nothing of a run in it yet
  extra=(); [ -f "$d/config.json" ] && extra=(--resume)
  .venv/bin/turret train --env "$env" --method turret --model.preset "$preset" \
    --total-timesteps 300000 --seed "$seed" --run-dir "$d" --torch-threads 1 --env-threads 1 \
    "${extra[@]}" && touch "$d/FINISHED" && rm -rf "$d/checkpoints"
done
