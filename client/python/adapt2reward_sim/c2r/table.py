"""``python -m adapt2reward_sim.c2r.table``: the RL results of ``rl.py`` runs as the paper's
tables: success rate (%) after the same budget of episodes, per task (seen or unseen by the
reward model) and scene variant, for each reward (the server's, with and without CEM; the
hand-crafted criterion; random), as markdown, CSV and a PNG bar chart; cells with several
training seeds are their mean."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from ..plots import grouped_bars
from .tasks import TASKS
from .variants import VARIANTS

COLUMNS = (
    ("server", True, "Adapt2Reward (server) + CEM"),
    ("server", False, "Adapt2Reward (server), no CEM"),
    ("handcrafted", True, "hand-crafted + CEM"),
    ("random", True, "random reward + CEM"),
)


def load(runs: Path) -> list[dict[str, object]]:
    out = []
    for f in sorted(runs.glob("*/eval.json")):
        out.append(json.loads(f.read_text()))
    return out


def rows_of(results: list[dict[str, object]]) -> list[dict[str, object]]:
    cells: dict[tuple[str, str], dict[str, object]] = {}
    for r in results:
        key = (str(r["task"]), str(r["variant"]))
        cfg = r["config"]
        assert isinstance(cfg, dict)
        col = next(c[2] for c in COLUMNS if c[0] == r["reward"] and c[1] == bool(cfg["cem"]))
        row = cells.setdefault(
            key,
            {
                "task": key[0],
                "instruction": TASKS[key[0]].instruction,
                "seen": TASKS[key[0]].split == "train",
                "variant": key[1],
            },
        )
        seeds = row.setdefault("per_seed", {})
        assert isinstance(seeds, dict)
        seeds.setdefault(col, []).append(100.0 * float(r["eval_success_rate"]))  # type: ignore[arg-type]
        row[col] = float(np.mean(seeds[col]))
        row["seeds"] = max(len(v) for v in seeds.values())
        row["episodes"] = cfg["episodes"]
        row["trials"] = r["eval_trials"]
        if r["reward"] == "server":
            row["model_id"] = r["model_id"]
    order = {v: i for i, v in enumerate(VARIANTS)}
    return [
        cells[k] for k in sorted(cells, key=lambda k: (order[k[1]], not cells[k]["seen"], k[0]))
    ]


def write(rows: list[dict[str, object]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    names = [c[2] for c in COLUMNS]
    fields = ["task", "instruction", "seen", "variant", *names, "seeds", "episodes", "trials"]
    fields.append("model_id")
    with (out / "rl_success.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    head = "| task | seen by the reward model | variant | " + " | ".join(names) + " |"
    lines = [head, "| --- | --- | --- |" + " ---: |" * len(names)]

    def cell(r: dict[str, object], n: str) -> str:
        if n not in r:
            return "-"
        per = r["per_seed"][n]  # type: ignore[index]
        each = f" ({', '.join(f'{v:.0f}' for v in per)})" if len(per) > 1 else ""
        return f"{r[n]:.0f}{each}"

    for r in rows:
        vals = " | ".join(cell(r, n) for n in names)
        lines.append(
            f"| {r['instruction']} | {'yes' if r['seen'] else 'no'} | {r['variant']} | {vals} |"
        )
    if rows:
        lines.append("")
        lines.append(
            f"Success % over {rows[0].get('trials')} fresh seeds of the greedy policy after "
            f"{rows[0].get('episodes')} training episodes; one training seed per cell unless "
            f"several are given in brackets (the cell is their mean); "
            f"reward model `{next((r['model_id'] for r in rows if 'model_id' in r), '-')}`."
        )
    (out / "rl_success.md").write_text("\n".join(lines) + "\n")
    chart(rows, names, out / "rl_success.png")


def chart(rows: list[dict[str, object]], names: list[str], path: Path) -> None:
    labels = [f"{r['task']} [{r['variant']}{'' if r['seen'] else ', unseen'}]" for r in rows]
    series = {n: [float(r.get(n, np.nan)) for r in rows] for n in names}  # type: ignore[arg-type]
    grouped_bars(labels, series, path, title="RL success after the same budget (%)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=Path, required=True, help="folder of rl.py run folders")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    rows = rows_of(load(args.runs))
    write(rows, args.out)
    print((args.out / "rl_success.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
