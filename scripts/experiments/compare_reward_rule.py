#!/usr/bin/env python3
"""Issue 9: the similarity against the success probability as the reward, over every report.

Every report of issue 9 records both scores of each model: the held-out evaluation
(``docs/results/heldout9/*/report.json``: ``auc`` and ``auc_success_probability`` per group),
the camera sweep (``docs/results/sweep/*/auc.csv``: the camera cells' ``auc_reward`` and
``auc_success_probability``) and the planner's candidate sets
(``docs/results/ranking/*/ranking.csv``: AUC within the sets and top-1 by each). A model whose
reward already is the success probability (both columns equal everywhere) has nothing to
compare and is left out. Prints, per measure, in how many models the success probability is
the higher, and writes the per-model figures as CSV with ``--out``.

    python scripts/experiments/compare_reward_rule.py [--results docs/results] [--out F.csv]
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path

TASKS = ("close_drawer", "move_faucet_handle", "push_cup_away", "push_cup_left_to_right")


def _same(pairs: list[tuple[float, float]]) -> bool:
    return all(a == b for a, b in pairs)


def heldout(results: Path) -> list[dict[str, float | str]]:
    rows = []
    for f in sorted(results.glob("heldout9/*/report.json")):
        groups = json.loads(f.read_text())["groups"]
        pairs = [(g["auc"], g.get("auc_success_probability")) for g in groups]
        if any(b is None for _, b in pairs) or _same(pairs):
            continue
        rows.append(
            {
                "measure": "held-out mean AUC",
                "model": f.parent.name,
                "similarity": statistics.mean(a for a, _ in pairs),
                "success_probability": statistics.mean(b for _, b in pairs),
            }
        )
    return rows


def sweep(results: Path) -> list[dict[str, float | str]]:
    rows = []
    for f in sorted(results.glob("sweep/*/auc.csv")):
        cells = [r for r in csv.DictReader(f.open()) if r["kind"] == "camera"]
        pairs = [(float(r["auc_reward"]), float(r["auc_success_probability"])) for r in cells]
        if _same(pairs):
            continue
        for task in TASKS:
            mine = [r for r in cells if r["task"] == task]
            rows.append(
                {
                    "measure": f"sweep camera mean AUC, {task}",
                    "model": f.parent.name,
                    "similarity": statistics.mean(float(r["auc_reward"]) for r in mine),
                    "success_probability": statistics.mean(
                        float(r["auc_success_probability"]) for r in mine
                    ),
                }
            )
    return rows


def ranking(results: Path) -> list[dict[str, float | str]]:
    rows = []
    for f in sorted(results.glob("ranking/*/ranking.csv")):
        sets = list(csv.DictReader(f.open()))
        if not sets or "auc_success_probability" not in sets[0]:
            continue
        pairs = [(float(r["auc_reward"]), float(r["auc_success_probability"])) for r in sets]
        if _same(pairs):
            continue
        for measure, a, b in (
            ("AUC within the planner's sets", "auc_reward", "auc_success_probability"),
            ("planner top-1", "top1_reward", "top1_success_probability"),
        ):
            rows.append(
                {
                    "measure": measure,
                    "model": f.parent.name,
                    "similarity": statistics.mean(float(r[a]) for r in sets),
                    "success_probability": statistics.mean(float(r[b]) for r in sets),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results"))
    ap.add_argument("--out", type=Path, help="write the per-model figures here (CSV)")
    args = ap.parse_args(argv)
    rows = heldout(args.results) + sweep(args.results) + ranking(args.results)
    print("| measure | success probability higher | equal | models |")
    print("| --- | ---: | ---: | ---: |")
    for measure in dict.fromkeys(str(r["measure"]) for r in rows):
        mine = [r for r in rows if r["measure"] == measure]
        higher = sum(float(r["success_probability"]) > float(r["similarity"]) for r in mine)
        equal = sum(float(r["success_probability"]) == float(r["similarity"]) for r in mine)
        print(f"| {measure} | {higher} | {equal} | {len(mine)} |")
    if args.out:
        with args.out.open("w", newline="") as fh:
            w = csv.DictWriter(
                fh, fieldnames=["measure", "model", "similarity", "success_probability"]
            )
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
