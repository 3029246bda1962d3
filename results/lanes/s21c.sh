#!/bin/bash
# Session 21, lane B after Centipede-6-pjl (s21b.sh): the default fine-tuning (init-akl) from it on Centipede-8, seeds 1-2.
cd /work/main
while kill -0 13981 2>/dev/null; do sleep 20; done
.venv/bin/turret experiment transfer-study --scale local --out results/experiments/transfer-study/local --workers 1 --methods init-akl-pjl --seeds 1 --seeds 2
