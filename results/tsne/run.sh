#!/usr/bin/env bash
# t-SNE of source and target trajectories with the paper's distance D (Fig. 4): TURRET's
# default transfer against MLP PPO, on committed runs that keep their checkpoints.
#   Centipede-12: the default from Centipede-6-pjl2m-tkl at x0.6 (transfer-study-c12,
#     334k steps) against MLP PPO (size-transfer, 1M steps), each with both sources;
#   Walker2d: the default from Hopper-pjl2m-tkl (morphology-study, 82k steps) against MLP
#     PPO (morphology-study, 82k steps).
# Run from the repository root: bash results/tsne/run.sh
set -euo pipefail
out=results/tsne
tsne() { turret tsne --run "$1" --out "$2" "${@:3}" > "${2%.png}.txt"; }
for s in 1 2 3; do
  tsne results/experiments/transfer-study-c12/local/Centipede-12/init-pjl2m-tkl-std6__s$s \
    $out/Centipede-12/turret__s$s.png --source Centipede-6-pjl2m-tkl --source Centipede-4-pjl2m-tkl
  tsne results/experiments/size-transfer/local/Centipede-12/ppo__s$s \
    $out/Centipede-12/mlp__s$s.png --source Centipede-6-mlp --source Centipede-4-mlp
  tsne results/experiments/morphology-study/local/Walker2d/default__s$s \
    $out/Walker2d/turret__s$s.png --source Hopper-pjl2m-tkl --source Centipede-4-pjl2m-tkl
  tsne results/experiments/morphology-study/local/Walker2d/ppo__s$s \
    $out/Walker2d/mlp__s$s.png --source Hopper-mlp --source Centipede-4-mlp
done
