#!/bin/bash
# Issue 17, deliverable 3 (session 29): Centipede-4's target-KL local-head source for 3M steps.
# Its two 2M seeds (`turret-sources`, local scale) end just below SPEC §1's 1683-3601 by
# training return (1495.7, 1620.1) and still rising; the four other robots' 2M sources are
# inside their ranges. Same run as the spec's `turret-tkl` (lean network, local per-joint
# head, PPO's early stop at approx KL 0.02, 16 envs) but 3M steps, so LR anneals over 3M.
# Resumable: rerun after a stop. Exports the finished run as zoo entry Centipede-4-pjl3m-tkl.
# Usage: [SEED=N] bash results/turret_sources/run3m.sh  (SEED other than 1: entry ...-sN)
set -e
cd "$(dirname "$0")/../.."
SEED=${SEED:-1}
RUN=results/experiments/turret-sources/local3m/Centipede-4/turret-tkl__s$SEED
NAME=Centipede-4-pjl3m-tkl; [ "$SEED" = 1 ] || NAME=$NAME-s$SEED
resume=(); [ -f "$RUN/config.json" ] && resume=(--resume)
.venv/bin/turret train --env Centipede-4 --method turret --model.action-decoder per_joint_local \
  --ppo.target-kl 0.02 --num-envs 16 --seed "$SEED" --total-timesteps 3000000 \
  --checkpoint-every 10 --run-dir "$RUN" "${resume[@]}"
.venv/bin/python -m turret.experiments.zoo "$RUN" "$NAME"
