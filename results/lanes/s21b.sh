#!/bin/bash
# Session 21, lane B: the Centipede-6 local-decoder source (issue 17).
cd /work/main
bash results/transfer_study/local_decoder.sh Centipede-6
