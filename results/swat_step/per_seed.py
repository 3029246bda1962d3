"""Jumpstart, AUC and final return of each run directory given, with `turret report`'s metric
functions (the report itself gives IQMs over seeds).

Run from the repository root: ``.venv/bin/python results/swat_step/per_seed.py RUN_DIR ...``.
"""

from __future__ import annotations

import sys

from turret.analysis.metrics import area_under_curve, final_return, read_curve, run_jumpstart


def main(run_dirs: list[str]) -> None:
    for d in run_dirs:
        steps, values = read_curve(d)
        print(
            f"{d}: steps {int(steps[-1])} jumpstart {run_jumpstart(d, steps, values):.1f} "
            f"AUC {area_under_curve(steps, values):.1f} final {final_return(steps, values):.1f}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
