#!/bin/bash
# Session 21, lane B after Centipede-6-pjl: the default fine-tuning (init-akl) from it on Centipede-8, 3 seeds.
cd /work/main
.venv/bin/turret experiment transfer-study --scale local --out results/experiments/transfer-study/local --workers 1 --methods init-akl-pjl
