#!/bin/bash
# The per-joint head's input (docs/transfer_study.md): NerveNet's output MLP reads
# a joint's own K-step neighbourhood only, TURRET's per-joint head also the global s_emb.
# Train Centipede-4 and -6 sources with the local head (--model.action-decoder
# per_joint_local), as Centipede-4-pj / -6-pj were trained otherwise (600k steps, seed 1,
# 16 envs, lean preset), export them as Centipede-N-pjl, then drive Centipede-6, -8, -12
# zero-shot (results/nervenet_zero_shot/sources.sh) and their own robot. Resumable: rerun
# after a stop. 28-35 min per source on 2026-12-16, about 65 min on 2026-12-17 (this
# machine ran slower: 12 s per update against 4.5); run one robot per copy:
# Usage: bash results/transfer_study/local_decoder.sh [ROBOT...]   (default Centipede-6 Centipede-4)
set -e
cd "$(dirname "$0")/../.."
robots=("$@"); [ ${#robots[@]} -eq 0 ] && robots=(Centipede-6 Centipede-4)
for robot in "${robots[@]}"; do
  run=results/zoo_runs/$robot-pjl
  resume=(); [ -d "$run" ] && resume=(--resume)  # a complete run resumes as a no-op
  .venv/bin/turret train --env "$robot" --method turret --total-timesteps 600000 --seed 1 \
    --num-envs 16 --model.preset lean --model.action-decoder per_joint_local \
    --run-dir "$run" "${resume[@]}"
  .venv/bin/python -m turret.experiments.zoo "$run" "$robot-pjl"
  out=results/transfer_study/zero_shot_${robot}-pjl.txt
  bash results/nervenet_zero_shot/sources.sh "$robot-pjl" > "$out"
  echo "== $robot-pjl on $robot (own robot)" >> "$out"
  .venv/bin/turret eval --run "$robot-pjl" --episodes 16 2>&1 | tail -n 2 >> "$out"
done
