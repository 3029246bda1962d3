#!/usr/bin/env bash
# A/B of `turret train --compile` (docs/structured_policy.md): the `lean` network on
# Centipede-8, 6 updates of 2048 steps, 4 envs, one torch thread, with and without it.
# Run from the repository root on a quiet machine: benchmarks/bench_compile.sh
set -euo pipefail
out=$(mktemp -d)
for flag in eager compile; do
  extra=(); [ "$flag" = compile ] && extra=(--compile)
  start=$(date +%s.%N)
  .venv/bin/turret train --env Centipede-8 --method turret --total-timesteps 12288 --num-envs 4 \
    --torch-threads 1 --seed 0 --run-dir "$out/$flag" "${extra[@]}" > "$out/$flag.log" 2>&1
  echo "$flag: wall $(echo "$(date +%s.%N) - $start" | bc) s"
  .venv/bin/python - "$out/$flag/metrics.csv" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
times = [float(r["time/rollout_s"]) + float(r["time/optimize_s"]) for r in rows]
print("  seconds per update:", [round(t, 2) for t in times])
print(f"  mean of updates 2-{len(times)}: {sum(times[1:]) / (len(times) - 1):.2f} s")
PY
done
rm -rf "$out"
