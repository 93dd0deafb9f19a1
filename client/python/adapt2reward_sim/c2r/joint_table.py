"""``python -m adapt2reward_sim.c2r.joint_table``: one table of reward models on both domains'
held-out sets (``scripts/experiments/joint.sh``): the mean ROC-AUC of the reward on MetaWorld's
held-out variants (``a2r eval`` on ``data/metaworld/heldout``: the 4 target tasks, ``train`` and
``test1`` to ``test3``), on the MetaWorld camera sweep (``sweep.py score``: the mean over the
visible camera cells, the held-out azimuth band, and the colour and lighting cells), and on the
Concept2Robot-style held-out set (``a2r eval`` on ``data/c2r/heldout``: the 12 training tasks
and the held-out tasks, per scene variant). Writes ``summary.md``, ``summary.csv`` and
``summary.png``.

usage: python -m adapt2reward_sim.c2r.joint_table --out DIR NAME=EVAL_DIR ...
    (EVAL_DIR holds ``metaworld/report.json``, ``c2r/report.json``, ``sweep/run.json``)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from ..plots import grouped_bars
from .tasks import TASKS, TRAIN_TASKS
from .variants import VARIANTS

MW_TASKS = (
    "closing drawer",
    "moving the handle of the faucet",
    "moving cup away from the camera",
    "pushing cup from left to right",
)
MW_VARIANTS = ("train", "test1", "test2", "test3")
SWEEP_PARTS = (
    ("camera_mean", "cameras"),
    ("band_mean", "held-out band"),
    ("appearance_mean", "colours + light"),
)


def _mean(xs: list[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else math.nan


def _groups(path: Path) -> list[dict[str, object]]:
    if not path.is_file():
        return []
    return list(json.loads(path.read_text())["groups"])


def row(name: str, d: Path) -> dict[str, float | str]:
    """The table row of the model evaluated in ``d``."""
    out: dict[str, float | str] = {"model": name}
    mw = _groups(d / "metaworld" / "report.json")
    for v in MW_VARIANTS:
        aucs = [float(g["auc"]) for g in mw if g["variant"] == v and g["task"] in MW_TASKS]  # type: ignore[arg-type]
        out[f"MetaWorld {v}"] = _mean(aucs)
    sweep = d / "sweep" / "run.json"
    summary = json.loads(sweep.read_text())["summary"] if sweep.is_file() else {}
    for key, label in SWEEP_PARTS:
        out[f"sweep {label}"] = _mean([float(s[key]) for s in summary.values()])
    c2r = _groups(d / "c2r" / "report.json")
    seen = {TASKS[k].instruction for k in TRAIN_TASKS}
    for part, keep in (("seen", True), ("unseen", False)):
        for v in VARIANTS:
            out[f"C2R {part} {v}"] = _mean(
                [float(g["auc"]) for g in c2r if g["variant"] == v and (g["task"] in seen) == keep]  # type: ignore[arg-type]
            )
    return out


def _fmt(x: float | str) -> str:
    if isinstance(x, str):
        return x
    return "-" if math.isnan(x) else f"{x:.3f}"


def write(rows: list[dict[str, float | str]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    with (out / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    lines = ["| " + " | ".join(cols) + " |", "| --- |" + " ---: |" * (len(cols) - 1)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    (out / "summary.md").write_text(
        "Mean ROC-AUC of the reward (MetaWorld: 4 target tasks; C2R: per variant, the 12"
        " training tasks (seen) and the held-out tasks (unseen)).\n\n" + "\n".join(lines) + "\n"
    )
    groups = cols[1:]
    grouped_bars(
        groups,
        {str(r["model"]): [float(r[c]) for c in groups] for r in rows},
        out / "summary.png",
        title="reward ROC-AUC on both domains' held-out sets",
        ylabel="ROC-AUC",
        ylim=(0.3, 1.0),
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="reward models on both domains' held-out sets")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("models", nargs="+", help="NAME=EVAL_DIR")
    args = ap.parse_args(argv)
    rows = [row(m.split("=", 1)[0], Path(m.split("=", 1)[1])) for m in args.models]
    write(rows, args.out)
    print((args.out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
