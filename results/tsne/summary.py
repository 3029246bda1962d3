"""The t-SNE runs' distances, per task, method and source: mean and per-seed values.

Run from the repository root after results/tsne/run.sh: python results/tsne/summary.py
"""

import json
from collections import defaultdict
from pathlib import Path

rows = defaultdict(list)
for path in sorted(Path("results/tsne").glob("*/*__s*.json")):
    task, arm = path.parent.name, path.stem.split("__")[0]
    data = json.loads(path.read_text())
    for d in data["distances"]:
        rows[task, arm, d["source"]].append(d)
print("| task | method | source | seeds | pairs | D | D_rel | D_embedding_rel |")
print("|---|---|---|---:|---|---|---|---|")


def cell(ds: list[dict], key: str, digits: int) -> str:
    """The mean of ``key`` over seeds, then each seed's value."""
    vals = [d[key] for d in ds]
    mean = sum(vals) / len(vals)
    return f"{mean:.{digits}f} ({' / '.join(f'{v:.{digits}f}' for v in vals)})"


for (task, arm, source), ds in rows.items():
    pairs = " / ".join(str(d["pairs"]) for d in ds)
    print(
        f"| {task} | {arm} | {source} | {len(ds)} | {pairs} | {cell(ds, 'D', 2)} | "
        f"{cell(ds, 'D_rel', 3)} | {cell(ds, 'D_embedding_rel', 3)} |"
    )
