#!/bin/bash
# The noise control of the local-head start (docs/transfer_study.md, "The local
# per-joint head"): an untrained local-head network with Centipede-6-pjl's normaliser and
# log-std, fine-tuned on Centipede-8 exactly as the transfer-study arm init-akl-pjl
# (adaptive-KL 0.01, 81,920 steps, 16 envs, 8 jumpstart episodes). Resumable.
# Usage: bash results/transfer_study/noise_local.sh [SEED...]   (default 1)
set -e
cd "$(dirname "$0")/../.."
T=.venv/bin/turret
noise=results/controls/noise_Centipede-6-pjl
[ -d "$noise" ] || $T untrained --env Centipede-6 --run-dir "$noise" \
  --normaliser-from Centipede-6-pjl --log-std-from Centipede-6-pjl \
  --model.action-decoder per_joint_local
seeds=("$@"); [ ${#seeds[@]} -eq 0 ] && seeds=(1)
for seed in "${seeds[@]}"; do
  run=results/transfer_study/noise_init_pjl/s$seed
  resume=(); [ -d "$run" ] && resume=(--resume)
  $T train --env Centipede-8 --method turret --model.action-decoder per_joint_local \
    --init-from "$noise" --ppo.adaptive-kl 0.01 --total-timesteps 81920 --seed "$seed" \
    --num-envs 16 --jumpstart-episodes 8 --run-dir "$run" "${resume[@]}"
done
