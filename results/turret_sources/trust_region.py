"""Per-200k-step means of a run's training return, approx KL, clip fraction and entropy,
and its training speed (steps per second of training time) in each 200k.

The structured networks at PPO's annealed rate leave the trust
region as their std shrinks. Usage:
    python results/turret_sources/trust_region.py RUN_DIR [RUN_DIR ...]
trust_region.txt is its output for the runs of docs/transfer_study.md's table; the
metrics.csv of the runs that are not committed elsewhere are copied beside this file.
"""

import sys
from pathlib import Path

import numpy as np

from turret.analysis.metrics import RETURN_KEY, read_curve

BIN = 200_000
COLUMNS = (RETURN_KEY, "losses/approx_kl", "losses/clipfrac", "losses/entropy")


def table(run: Path) -> str:
    all_steps, elapsed = read_curve(run, "time")  # training seconds, summed over resumed pieces
    bin_of_update = all_steps // BIN
    bins = np.unique(bin_of_update)
    means = []  # [column][bin]: NaN where a bin has no finite value of the column
    for column in COLUMNS:
        steps, values = read_curve(run, column)
        of_bin = steps // BIN
        means.append([values[of_bin == b].mean() if (of_bin == b).any() else np.nan for b in bins])
    lines = [
        f"{run} ({int(all_steps[-1])} steps)",
        "steps       return  approx_kl  clipfrac  entropy  steps/s",
    ]
    for i, b in enumerate(bins):
        m = [column[i] for column in means]
        in_bin = np.flatnonzero(bin_of_update == b)
        lo = max(in_bin[0] - 1, 0)  # from the bin's previous update, so one-update bins count
        span = elapsed[in_bin[-1]] - elapsed[lo]
        sps = (all_steps[in_bin[-1]] - all_steps[lo]) / span if span > 0 else np.nan
        lines.append(
            f"{int(b) * BIN // 1000:>4}k+ {m[0]:>10.1f} {m[1]:>10.3f} {m[2]:>9.2f} {m[3]:>8.2f}"
            f" {sps:>8.0f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print("\n\n".join(table(Path(a)) for a in sys.argv[1:]))
