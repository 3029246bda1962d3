"""Mean training return per 100k steps and the final return (last 10%) of run or zoo dirs.

.venv/bin/python results/baseline_sources/per_100k.py DIR [DIR...]
"""

import sys

from turret.analysis.metrics import final_return, read_curve

for d in sys.argv[1:]:
    steps, returns = read_curve(d)
    bins = [returns[(steps > k * 100_000) & (steps <= (k + 1) * 100_000)] for k in range(10)]
    means = " ".join(f"{b.mean():.0f}" if len(b) else "-" for b in bins)
    print(f"{d}: final {final_return(steps, returns):.1f}; per 100k: {means}")
