#!/bin/bash
# Session 21, lane A after Centipede-4-pjl (s21a.sh): init-akl-pjl on Centipede-8, seed 3.
cd /work/main
while kill -0 13980 2>/dev/null; do sleep 20; done
.venv/bin/turret experiment transfer-study --scale local --out results/experiments/transfer-study/local --workers 1 --methods init-akl-pjl --seeds 3
