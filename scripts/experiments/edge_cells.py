#!/usr/bin/env python3
"""Issue 9: a sweep run against a baseline run, on the sweep's edge cells and on the rest.

The randomised training scenes draw their cameras uniformly over the sweep's own range
(``appearance.AZIMUTH_RANGE``, ``ELEVATION_RANGE``, ``DISTANCE_RANGE``), so the sweep's
outermost cells lie on the training distribution's edge. This tells whether a model gains there
or everywhere (issue 9: a widened training range gained no more on the edge cells than its
control; docs/results/issue9.md). It splits the camera cells
of two ``sweep score`` runs (``auc.csv``, the same episodes) into *edge* cells (azimuth ±120°,
elevation -15° or -65°, or distance 0.8 / 1.8 m) and *inner* cells, and prints, per task and
over all tasks, each group's mean AUC (by the success probability, or ``--score reward``) in
both runs, the mean paired change and how many cells rose and fell; ``--out`` writes it as CSV.

    python scripts/experiments/edge_cells.py --base docs/results/sweep/default-views-16x16 \\
        --run runs/sweep/wide-ft-a2r-112x84 [--run …] [--out edge_cells.csv]
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from adapt2reward_sim.metaworld.appearance import AZIMUTH_RANGE, DISTANCE_RANGE, ELEVATION_RANGE
from adapt2reward_sim.metaworld.sweep import read_auc_csv


def is_edge(row: dict[str, Any]) -> bool:
    """Whether a camera cell lies on the edge of the sweep's (and the training scenes') range:
    at an end of its azimuth, elevation or distance range."""
    return any(
        abs(row[k] - end) < 1e-6
        for k, ends in (
            ("azimuth_offset", AZIMUTH_RANGE),
            ("elevation", ELEVATION_RANGE),
            ("distance", DISTANCE_RANGE),
        )
        for end in ends
    )


def camera_cells(path: Path, column: str) -> dict[tuple[str, str], tuple[bool, float]]:
    """(task, cell) → (edge?, AUC) over the visible camera cells of the run in ``path``."""
    cells = {}
    for r in read_auc_csv(path / "auc.csv"):
        if r["kind"] == "camera" and not math.isnan(r[column]):
            cells[(r["task"], r["cell"])] = (is_edge(r), r[column])
    return cells


def compare(
    base: dict[tuple[str, str], tuple[bool, float]],
    run: dict[tuple[str, str], tuple[bool, float]],
) -> list[dict[str, Any]]:
    """Per task (and ``all``) and group (edge, inner): both runs' mean AUC over the cells both
    hold, the mean paired change and the cells that rose / fell."""
    shared = sorted(set(base) & set(run))
    if not shared:
        raise SystemExit("the two runs share no camera cells: were they scored on one sweep?")
    rows = []
    for task in [*sorted({t for t, _ in shared}), "all"]:
        for group, edge in (("edge", True), ("inner", False)):
            keys = [k for k in shared if (task == "all" or k[0] == task) and base[k][0] == edge]
            if not keys:
                continue
            b = [base[k][1] for k in keys]
            r = [run[k][1] for k in keys]
            delta = [y - x for x, y in zip(b, r, strict=True)]
            rows.append(
                {
                    "task": task,
                    "cells": group,
                    "n": len(keys),
                    "base_mean": statistics.mean(b),
                    "run_mean": statistics.mean(r),
                    "mean_change": statistics.mean(delta),
                    "rose": sum(d > 0 for d in delta),
                    "fell": sum(d < 0 for d in delta),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="the baseline run's directory")
    ap.add_argument("--run", type=Path, action="append", required=True, help="a run to compare")
    ap.add_argument(
        "--score", choices=("success_probability", "reward"), default="success_probability"
    )
    ap.add_argument("--out", type=Path, help="write the table as CSV here")
    args = ap.parse_args(argv)
    column = f"auc_{args.score}"
    base = camera_cells(args.base, column)
    table: list[dict[str, Any]] = []
    for run in args.run:
        for row in compare(base, camera_cells(run, column)):
            table.append({"run": run.name, **row})
    print(f"base: {args.base.name} (AUC of the {args.score.replace('_', ' ')})")
    for row in table:
        print(
            f"{row['run']:>28} {row['task']:>24} {row['cells']:>5} n={row['n']:>3}: "
            f"{row['base_mean']:.3f} -> {row['run_mean']:.3f} ({row['mean_change']:+.3f}; "
            f"{row['rose']} rose, {row['fell']} fell)"
        )
    if args.out:
        with args.out.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0].keys()))
            w.writeheader()
            w.writerows(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
