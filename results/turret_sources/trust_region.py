"""Per-200k-step means of a run's training return, approx KL and clip fraction.

Issue 17, session 24: the structured networks at PPO's annealed rate leave the trust
region as their std shrinks. Usage:
    python results/turret_sources/trust_region.py RUN_DIR [RUN_DIR ...]
trust_region.txt is its output for the runs of docs/transfer_study.md's table; the
metrics.csv of the runs that are not committed elsewhere are copied beside this file.
"""

import csv
import math
import sys
from pathlib import Path

BIN = 200_000
COLUMNS = ("charts/episodic_return", "losses/approx_kl", "losses/clipfrac", "losses/entropy")


def table(run: Path) -> str:
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    bins: dict[int, dict[str, list[float]]] = {}
    for row in rows:
        b = bins.setdefault(int(row["global_step"]) // BIN, {c: [] for c in COLUMNS})
        for c in COLUMNS:
            v = float(row[c])
            if not math.isnan(v):
                b[c].append(v)
    lines = [
        f"{run} ({rows[-1]['global_step']} steps)",
        "steps       return  approx_kl  clipfrac  entropy",
    ]
    for k, b in sorted(bins.items()):
        m = [sum(v) / len(v) if v else float("nan") for v in b.values()]
        lines.append(
            f"{k * BIN // 1000:>4}k+ {m[0]:>10.1f} {m[1]:>10.3f} {m[2]:>9.2f} {m[3]:>8.2f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print("\n\n".join(table(Path(a)) for a in sys.argv[1:]))
