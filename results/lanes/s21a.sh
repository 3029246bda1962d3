#!/bin/bash
# Session 21, lane A: finish Snowflake Ant (issue 18), eval it, then the Centipede-4 local-decoder source (issue 17).
cd /work/main
bash results/baseline_sources/run.sh snowflake Ant
.venv/bin/turret eval --run Ant-snowflake --episodes 16 > results/baseline_sources/ant_snowflake_eval.txt 2>&1
bash results/transfer_study/local_decoder.sh Centipede-4
