"""The PNN at the paper's settings beside GalilAI, on the same cells of each robot's gravity pane.

Reads the stores (or exported ``results.csv``) of the ``docs/results/sweeps/pnn-paper/`` sub-grid
sweeps and of the full panes' GalilAI runs (the current default, ``docs/results/iqm25/``, and the
shipped entry, ``docs/results/panes10/``), whose cells and seeds are the same (a cell's seed
depends only on the run seed and its two values). Prints per robot and detector: the seeds, the
in-distribution cells flagged, the shifted cells flagged, and the AUROC of the score for shifted
against in-distribution cells (pooled over seeds), on the sub-grid's cells only.

    python benchmarks/pnn_subgrid_compare.py --pnn DIR/hopper/results.db ... --galilai docs/results/iqm25/*/results.csv
"""

from __future__ import annotations

import argparse
import csv
import sqlite3
from collections import defaultdict
from pathlib import Path

import numpy as np

from galilai_detect.bench.metrics import auroc

Row = tuple[str, str, int, float, float, bool, bool, float]  # env, detector, seed, unseen, seen, in_dist, flagged, score


def _truthy(v: object) -> bool:
    return str(v).lower() in ("1", "true")


def read(path: Path) -> list[Row]:
    """The ``ok`` rows of a store or a ``results.csv``: (robot, detector, seed, unseen, seen, in
    distribution, flagged, score); the robot is the first word of the store's directory name
    (``hopper-gravity-mass-iqm25``, or ``hopper``)."""
    robot = path.parent.name.split("-")[0]
    if path.suffix == ".db":
        with sqlite3.connect(path) as db:
            rows = db.execute("select detector, seed, unseen_value, seen_value, in_distribution, is_ootd, score "
                              "from results where status = 'ok'").fetchall()
        return [(robot, d, int(s), float(u), float(v), bool(i), bool(f), float(sc)) for d, s, u, v, i, f, sc in rows]
    with path.open() as f:
        return [(robot, r["detector"], int(r["seed"]), float(r["unseen_value"]), float(r["seen_value"]),
                 _truthy(r["in_distribution"]), _truthy(r["is_ootd"]), float(r["score"]))
                for r in csv.DictReader(f) if r["status"] == "ok"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pnn", nargs="+", type=Path, required=True, help="the sub-grid sweeps' results.db / .csv")
    parser.add_argument("--galilai", nargs="*", type=Path, default=[], help="the gravity panes' results.db / .csv")
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="GalilAI seeds to read (default: all)")
    args = parser.parse_args()
    pnn = [r for p in args.pnn for r in read(p)]
    robots = {r[0] for r in pnn}
    cells = {(r[0], round(r[3], 4), round(r[4], 4)) for r in pnn}
    rows = list(pnn)
    for p in args.galilai:
        rows += [r for r in read(p) if (r[0], round(r[3], 4), round(r[4], 4)) in cells
                 and (args.seeds is None or r[2] in args.seeds)]
    groups: dict[tuple[str, str], list[Row]] = defaultdict(list)
    for r in rows:
        groups[(r[0], r[1])].append(r)
    print(f"{'robot':12s} {'detector':18s} seeds  in-distribution flagged  shifted flagged   AUROC")
    for robot in sorted(robots):
        for (pane, det), rs in sorted(groups.items()):
            if pane != robot:
                continue
            ids = [r for r in rs if r[5]]
            out = [r for r in rs if not r[5]]
            seeds = sorted({r[2] for r in rs})
            score = np.array([r[7] for r in ids + out])
            label = np.array([False] * len(ids) + [True] * len(out))
            a = auroc(score, label) if ids and out else float("nan")
            print(f"{pane:12s} {det:18s} {len(seeds):5d}  {sum(r[6] for r in ids):3d}/{len(ids):<3d} "
                  f"{np.mean([r[6] for r in ids]):.2f}              {sum(r[6] for r in out):3d}/{len(out):<3d} "
                  f"{np.mean([r[6] for r in out]):.2f}   {a:.2f}")
    print("cells: the sub-grid's (mass 0.4, 1.0, 1.6 x gravity -15.684, -11.768, -9.81, -6.686)")


if __name__ == "__main__":
    main()
