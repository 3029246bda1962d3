#!/bin/bash
# Session 21: noise control of the local-head start, seed 2 now, seed 3 after seed 1's lane (pid 18730).
cd /work/main
bash results/transfer_study/noise_local.sh 2
while kill -0 18730 2>/dev/null; do sleep 10; done
bash results/transfer_study/noise_local.sh 3
