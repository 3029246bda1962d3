#!/usr/bin/env bash
# The transfer study's size transfer Centipede-{6,4} -> Centipede-8 (
# docs/transfer_study.md). Run from the repository root; every step resumes or skips what
# is already there. Costs here (2 cores): the two sources ~33 min side by side, the grid
# about 9 h with 2 workers (30 arms x 3 seeds, 11-13 min per run two at a time; 2026-12-17 to 2026-12-18).
set -eu
T=.venv/bin/turret
# 1. Per-joint-decoder sources, default (lean) network otherwise, 600k steps each; shipped
#    in the zoo as Centipede-4-pj / Centipede-6-pj.
for n in 4 6; do
  d=results/sources/Centipede-$n-per_joint
  if [ ! -d turret/zoo/Centipede-$n-pj ]; then
    extra=(); [ -f "$d/config.json" ] && extra=(--resume)
    $T train --env Centipede-$n --method turret --model.action-decoder per_joint \
      --total-timesteps 600000 --seed 1 --num-envs 16 --run-dir "$d" "${extra[@]}"
    .venv/bin/python -m turret.experiments.zoo "$d" Centipede-$n-pj
  fi
done
# 2. Noise sources: untrained networks of the same architecture with the sources' normalisers.
for n in 4 6; do
  [ -d results/controls/noise_Centipede-$n-pj ] || $T untrained --env Centipede-$n \
    --run-dir results/controls/noise_Centipede-$n-pj --normaliser-from Centipede-$n-pj \
    --model.action-decoder per_joint
done
# 3. Zero-shot: each source (and each noise source) on Centipede-8 with its own weights.
for src in Centipede-6-pj Centipede-4-pj results/controls/noise_Centipede-6-pj; do
  for mode in --no-stochastic --stochastic; do
    echo "== $src $mode"; $T eval --run "$src" --env Centipede-8 --episodes 16 $mode
  done
done | tee results/transfer_study/zero_shot.txt
# 4. The one-factor grid and its report.
$T experiment transfer-study --scale local --out results/experiments/transfer-study/local --workers 2
$T report results/experiments/transfer-study/local
