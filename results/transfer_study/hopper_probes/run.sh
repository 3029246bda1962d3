#!/usr/bin/env bash
# Hopper -> Hopper fine-tuning step-size probes (2026-12-16; docs/transfer_study.md):
# one seed each, 51k steps, 4 envs, the zoo's paper Hopper as the start (as transfer-controls' init).
set -eu
T=.venv/bin/turret
OUT=${1:-results/transfer_study/hopper_probes}
common=(--env Hopper --method turret --model.preset paper --init-from Hopper --total-timesteps 51200 --num-envs 4 --seed 1 --jumpstart-episodes 0)
$T train "${common[@]}" --ppo.target-kl 0.02 --run-dir "$OUT/kl002_s1"
$T train "${common[@]}" --ppo.learning-rate 3e-5 --run-dir "$OUT/lr3e5_s1"
$T train "${common[@]}" --ppo.adaptive-kl 0.01 --run-dir "$OUT/akl001_s1"
