"""MGMM by retrieval mode beside DROMOS, per cell, from benchmark CSVs.

    python experiments/mode_table.py check-all=runs/check-all.csv learned=runs/learned.csv \
        paper=runs/paper.csv

Each argument is LABEL=CSV (`python -m mgmm_jax.bench` results); the MGMM rows of each are
that label's, and the DROMOS rows of any of them are DROMOS (car runs only). Per cell: the median wall time
of every run (s), the share solved (%) and the median length (m) over the scenes that every
column solved. The last row is over all cells: the geometric mean of the cells' median times,
the share of all runs solved and the median of the per-scene length ratio against the first
label. The mode to choose as MGMM's default is the fastest (that geometric mean) of those
whose success is within 0.5 % and whose length ratio is within 2 % of the best.
"""

from __future__ import annotations

import csv
import sys

import numpy as np


def load(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or any("=" not in a for a in argv):
        print(__doc__)
        return 2
    runs = {}  # column -> {(cell, instance): row}
    for arg in argv:
        label, path = arg.split("=", 1)
        for r in load(path):
            if r["robot"] != "car" or r["planner"] not in ("mgmm", "dromos"):
                continue
            col = label if r["planner"] == "mgmm" else r["planner"]
            cell = f"{r['family']}-{int(r['goals']) + 1}"
            runs.setdefault(col, {})[(cell, int(r["instance"]))] = r
    cols = [a.split("=", 1)[0] for a in argv] + [c for c in runs if c not in
                                                 [a.split("=", 1)[0] for a in argv]]
    cells = sorted({c for v in runs.values() for c, _ in v},
                   key=lambda c: (("random", "curve", "maze", "storage").index(c.split("-")[0]),
                                  int(c.split("-")[1])))
    head = "| cell | " + " | ".join(f"{c} time / solved / length" for c in cols) + " |"
    out = [head, "|---" * (len(cols) + 1) + "|"]
    gm = {c: [] for c in cols}
    solved = {c: [] for c in cols}
    ratio = {c: [] for c in cols}
    for cell in cells:
        keys = sorted(k for k in runs[cols[0]] if k[0] == cell)
        both = [k for k in keys if all(k in runs[c] and runs[c][k]["solved"] == "1" for c in cols)]
        row = [cell]
        for c in cols:
            rs = [runs[c][k] for k in keys if k in runs[c]]
            t = np.median([float(r["runtime_s"]) for r in rs])
            s = 100 * np.mean([r["solved"] == "1" for r in rs])
            ln = np.median([float(runs[c][k]["length"]) for k in both]) if both else np.nan
            gm[c].append(t)
            solved[c] += [r["solved"] == "1" for r in rs]
            ratio[c] += [float(runs[c][k]["length"]) / float(runs[cols[0]][k]["length"])
                         for k in both]
            row.append(f"{t:.3f} / {s:.0f} / {ln:.1f}")
        out.append("| " + " | ".join(row) + " |")
    row = ["all (geo. mean time / solved / length ratio)"]
    for c in cols:
        row.append(f"{np.exp(np.mean(np.log(gm[c]))):.3f} / {100 * np.mean(solved[c]):.1f} / "
                   f"{np.median(ratio[c]):.3f}")
    out.append("| " + " | ".join(row) + " |")
    print("\n".join(out))
    modes = [c for c in cols if c in [a.split("=", 1)[0] for a in argv]]
    best_s = max(100 * np.mean(solved[c]) for c in modes)
    ok = [c for c in modes if 100 * np.mean(solved[c]) >= best_s - 0.5
          and np.median(ratio[c]) <= min(np.median(ratio[m]) for m in modes) * 1.02]
    pick = min(ok, key=lambda c: np.exp(np.mean(np.log(gm[c]))))
    print(f"\nfastest mode at equal success (0.5 %) and length (2 %): {pick}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
