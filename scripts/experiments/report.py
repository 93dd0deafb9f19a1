"""Issue 5's result tables from the runs: offline AUC (``runs/*/eval/report.json``) and
closed-loop VMPC success (``runs/vmpc/*/trials.jsonl``), as markdown, CSV and a PNG chart.

usage: python scripts/experiments/report.py [--runs runs] [--out docs/results]
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from adapt2reward_sim.plots import grouped_bars

TARGETS = {
    "closing drawer": "close_drawer",
    "moving cup away from the camera": "push_cup_away",
    "moving the handle of the faucet": "move_faucet_handle",
    "pushing cup from left to right": "push_cup_left_to_right",
}
TRAIN_TASKS = {
    "opening drawer": "open_drawer",
    "pushing cup from right to left": "push_cup_right_to_left",
    "poking cup so lightly that it doesn't or almost doesn't move": "poke_cup",
}
VARIANTS = ["train", "test1", "test2", "test3"]
KIND_NAMES = {"a2r": "Adapt2Reward", "bce": "BCE ablation", "nofail": "no failure data"}


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None or np.isnan(x) else f"{x:.{digits}f}"


def load_evals(runs: Path) -> dict[str, dict[tuple[str, str], float]]:
    out: dict[str, dict[tuple[str, str], float]] = {}
    for rep in sorted(runs.glob("*/eval/report.json")):
        name = rep.parent.parent.name
        groups = json.loads(rep.read_text())["groups"]
        out[name] = {
            (g["task"], g["variant"]): (np.nan if g["auc"] is None else float(g["auc"]))
            for g in groups
        }
        probs = {
            (g["task"], g["variant"]): float(g["auc_success_probability"])
            for g in groups
            if g.get("auc_success_probability") is not None
        }
        if probs:
            out[name + " (success probability)"] = probs
    return out


def auc_tables(evals: dict[str, dict[tuple[str, str], float]], out: Path) -> list[str]:
    lines = ["## Offline: success-vs-failure ROC-AUC on held-out episodes", ""]
    lines += [
        "Mean over the task set named; 48 episodes (24 successes, 24 failures) per task and "
        "variant, over 3 scene seeds.",
        "",
        "| model | tasks | " + " | ".join(VARIANTS) + " |",
        "| --- | --- |" + " ---: |" * len(VARIANTS),
    ]
    rows = []
    for name, g in evals.items():
        split = name.split("-")[0]
        if name.endswith("(success probability)") and split == "task":
            continue  # no pools for the unseen targets
        sets = [("4 targets (trained)" if split == "env" else "4 targets (unseen)", TARGETS)]
        if split == "task":
            sets.append(("3 training tasks", TRAIN_TASKS))
        for label, tasks in sets:
            vals = [float(np.nanmean([g.get((t, v), np.nan) for t in tasks])) for v in VARIANTS]
            rows.append([name, label, *vals])
            lines.append(f"| {name} | {label} | " + " | ".join(_fmt(x) for x in vals) + " |")
    with (out / "auc_summary.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "tasks", *VARIANTS])
        w.writerows(rows)
    lines += ["", "Per task (each model's own evaluation tasks):", ""]
    for name, g in evals.items():
        tasks = {**TARGETS, **(TRAIN_TASKS if name.startswith("task-") else {})}
        lines += [f"**{name}**", "", "| task | " + " | ".join(VARIANTS) + " |"]
        lines.append("| --- |" + " ---: |" * len(VARIANTS))
        for t in tasks:
            lines.append(f"| {t} | " + " | ".join(_fmt(g.get((t, v))) for v in VARIANTS) + " |")
        lines.append("")
    with (out / "auc_by_task.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "task", "variant", "auc"])
        for name, g in evals.items():
            for (t, v), a in sorted(g.items()):
                w.writerow([name, t, v, a])
    return lines


def load_vmpc(runs: Path) -> dict[str, list[dict[str, object]]]:
    out = {}
    for p in sorted((runs / "vmpc").glob("*/trials.jsonl")):
        out[p.parent.name] = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
    return out


def vmpc_tables(vmpc: dict[str, list[dict[str, object]]], out: Path) -> list[str]:
    # Success per (row, task, variant) and trial (seed, index).
    cells: dict[tuple[str, str, str], dict[tuple[int, int], bool]] = defaultdict(dict)
    floors: dict[tuple[str, str], dict[tuple[int, int], float]] = defaultdict(dict)
    for name, trials in vmpc.items():
        for r in trials:
            key = (name, str(r["task"]), str(r["variant"]))
            tid = (int(r["seed"]), int(r["trial"]))  # type: ignore[call-overload]
            cells[key][tid] = bool(r["success"])
            if name == "oracle":
                floors[(str(r["task"]), str(r["variant"]))][tid] = float(
                    r["candidate_success_rate"]  # type: ignore[arg-type]
                )
    models = [n for n in vmpc if n not in ("random", "oracle")]
    lines = ["## Closed loop: MetaWorld visual-MPC success (%)", ""]
    lines += [
        "Columns: random (a random candidate executed), floor (the mean fraction of each trial's "
        "candidates that succeed: what a random pick gets on average, on the same candidates), "
        "oracle (the simulator's progress measure picks), then the models. Trial (seed, i) has "
        "the same start state and the same candidates in every column. Cells are "
        "`success % (trials)`; a model's trials are those it shares with random and oracle.",
        "",
    ]
    csv_rows: list[list[object]] = []
    for split, variants in (("env", ["test1", "test2", "test3"]), ("task", ["train"])):
        mine = [m for m in models if m.startswith(split + "-")]
        if not mine:
            continue
        title = (
            "Environment generalisation (trained on the 4 targets in `train`)"
            if split == "env"
            else "Task generalisation (trained on the 3 training tasks; targets unseen)"
        )
        lines += [f"### {title}", ""]
        cols = ["random", "floor", "oracle", *mine]
        lines.append("| task | variant | " + " | ".join(cols) + " |")
        lines.append("| --- | --- |" + " ---: |" * len(cols))
        pooled: dict[tuple[str, str], list[float]] = defaultdict(list)
        chart: list[list[object]] = []
        for task, key in TARGETS.items():
            for v in variants:
                base = set(cells[("random", key, v)]) & set(cells[("oracle", key, v)])
                vals: dict[str, tuple[float, int]] = {}
                for m in cols:
                    if m == "floor":
                        got = [floors[(key, v)][k] for k in base if k in floors[(key, v)]]
                    else:
                        c = cells[(m, key, v)]
                        got = [float(c[k]) for k in base if k in c]
                    vals[m] = (100.0 * float(np.mean(got)) if got else np.nan, len(got))
                    pooled[(task, m)] += got
                    csv_rows.append([split, task, v, m, vals[m][0], vals[m][1]])
                chart.append([split, task, v, 0, *[vals[m][0] for m in cols]])
                lines.append(
                    f"| {task} | {v} | "
                    + " | ".join(f"{_fmt(x, 1)} ({k})" for x, k in (vals[m] for m in cols))
                    + " |"
                )
        lines += ["", "Pooled over the variants above:", ""]
        lines.append("| task | " + " | ".join(cols) + " |")
        lines.append("| --- |" + " ---: |" * len(cols))
        for task in TARGETS:
            cells_txt = []
            for m in cols:
                got = pooled[(task, m)]
                cells_txt.append(
                    f"{_fmt(100.0 * float(np.mean(got)) if got else np.nan, 1)} ({len(got)})"
                )
            lines.append(f"| {task} | " + " | ".join(cells_txt) + " |")
        lines.append("")
        bar_chart(title, cols, chart, split, out / f"vmpc_{split}.png")
    with (out / "vmpc.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["split", "task", "variant", "column", "success_percent", "trials"])
        w.writerows(csv_rows)
    return lines


def bar_chart(
    title: str, cols: list[str], rows: list[list[object]], split: str, path: Path
) -> None:
    mine = [r for r in rows if r[0] == split]
    series = {c: [float(r[4 + i]) for r in mine] for i, c in enumerate(cols)}  # type: ignore[arg-type]
    groups = [f"{str(r[1])[:22]} [{r[2]}]" for r in mine]
    grouped_bars(groups, series, path, title=title + ": VMPC success (%)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    lines = ["# Issue 5 results (generated by scripts/experiments/report.py)", ""]
    lines += auc_tables(load_evals(a.runs), a.out)
    lines += vmpc_tables(load_vmpc(a.runs), a.out)
    (a.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
