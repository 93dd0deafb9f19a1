#!/usr/bin/env python3
"""Issue 9: test-time magnification on the held-out variants, through a running server.

Scores every episode of a held-out dataset (robot-episode format, e.g. robust.sh's
``data/metaworld/heldout``) as sent whole and as its central ``--zooms`` fractions (the server
resizes every frame to the model's input, so a fraction below 1 magnifies the centre), and
writes per task x variant the ROC-AUC of the success probability and of the reward for each
view and for the per-episode mean over the views (multi-scale at test time). Scores are cached
per (episode, zoom) in ``OUT/scores.jsonl``: a rerun resumes. Serve a single-view model (its
``views`` 1, e.g. a copy after ``a2r set-views --views 1``): a served model's own views would
apply on top of these crops.

    python scripts/experiments/zoom_heldout.py --data data/metaworld/heldout \\
        --addr 127.0.0.1:50191 --zooms 1 0.85 0.7 0.55 --out runs/zoom-heldout

``--combine RUN...`` scores nothing: it averages the cached scores of several such runs (e.g.
two models served in turn: an ensemble) per (episode, zoom) and writes the same tables for
the means into ``OUT``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from adapt2reward_sim.metaworld.sweep import centre_crop, mean_scores, roc_auc

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeDataset


def _auc(items: list[tuple[bool, float]]) -> float:
    pos = [v for s, v in items if s]
    neg = [v for s, v in items if not s]
    return roc_auc(pos, neg) if pos and neg else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--zooms", type=float, nargs="+", default=[1.0, 0.7])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--combine", type=Path, nargs="+", default=None, metavar="RUN")
    args = ap.parse_args(argv)
    ds = EpisodeDataset.open(args.data)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.combine:
        runs = [_read_scores(run / "scores.jsonl") for run in args.combine]
        ids = sorted({o["model_id"] for r in runs for o in r.values()})
        return _write_tables(ds, mean_scores(runs), args.zooms, args.out, "+".join(ids))
    path = args.out / "scores.jsonl"
    with RewardClient(args.addr) as client:
        client.wait_for_health(timeout=300.0)
        info = client.info()
        model_id = info.model_id
        scored: dict[tuple[str, float], dict[str, Any]] = {}
        if path.is_file():
            for line in path.read_text().splitlines():
                o = json.loads(line)
                if o["model_id"] == model_id and o.get("content_hash") == info.content_hash:
                    scored[(o["id"], o["zoom"])] = o
        t0, done = time.time(), 0
        with path.open("a") as f:
            for zoom in args.zooms:
                todo: dict[str, list[Any]] = {}
                for r in ds.records:
                    if (r.id, zoom) not in scored:
                        todo.setdefault(r.instruction, []).append(r)
                for instr, recs in todo.items():
                    for i in range(0, len(recs), args.batch):
                        chunk = recs[i : i + args.batch]
                        videos = [centre_crop(ds.load_frames(r.id), zoom) for r in chunk]
                        for r, s in zip(chunk, client.score(instr, videos), strict=True):
                            o = {
                                "id": r.id,
                                "zoom": zoom,
                                "model_id": model_id,
                                "content_hash": info.content_hash,
                                "reward": s.reward,
                                "success_probability": s.success_probability,
                            }
                            scored[(r.id, zoom)] = o
                            f.write(json.dumps(o) + "\n")
                        f.flush()
                        done += len(chunk)
                        print(
                            f"[zoom {zoom}] {done} scored, {time.time() - t0:.0f} s",
                            file=sys.stderr,
                        )
    return _write_tables(ds, scored, args.zooms, args.out, model_id)


def _read_scores(path: Path) -> dict[tuple[str, float], dict[str, Any]]:
    """A run's cached scores by (episode, zoom), each with its model id (``model_id``)."""
    scored: dict[tuple[str, float], dict[str, Any]] = {}
    for line in path.read_text().splitlines():
        o = json.loads(line)
        scored[(o["id"], o["zoom"])] = o
    return scored


def _write_tables(
    ds: EpisodeDataset,
    scored: dict[tuple[str, float], Any],
    zooms: list[float],
    out: Path,
    model_id: str,
) -> int:
    """``auc.csv`` and ``auc.md`` of the scored episodes, per task x variant and view."""
    views = [f"zoom{z:g}" for z in zooms] + ["mean"]
    groups: dict[tuple[str, str], list[Any]] = {}
    for r in ds.records:
        if all((r.id, z) in scored for z in zooms):
            groups.setdefault(
                (str(r.metadata.get("task_key", r.instruction)), r.variant), []
            ).append(r)
    rows = []
    for (task, variant), recs in sorted(groups.items()):
        row: dict[str, Any] = {"task": task, "variant": variant, "episodes": len(recs)}
        for field, short in (("success_probability", "p"), ("reward", "r")):
            per_view = [[float(scored[(r.id, z)][field]) for z in zooms] for r in recs]
            for k, view in enumerate(views):
                vals = [float(np.mean(v)) if view == "mean" else v[k] for v in per_view]
                row[f"{short}_{view}"] = _auc(
                    [(r.success, v) for r, v in zip(recs, vals, strict=True)]
                )
        rows.append(row)
    with (out / "auc.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"# Test-time magnification, held-out variants: `{model_id}`",
        "",
        "ROC-AUC of the success probability per task x variant, per view and for the mean of "
        "the views; last rows: the mean over tasks per variant.",
        "",
        "| task | variant | n | " + " | ".join(views) + " |",
        "| --- | --- | ---: | " + " | ".join("---:" for _ in views) + " |",
    ]
    for r in rows:
        cells = " | ".join(f"{r[f'p_{v}']:.3f}" for v in views)
        lines.append(f"| {r['task']} | {r['variant']} | {r['episodes']} | {cells} |")
    for variant in sorted({r["variant"] for r in rows}):
        sel = [r for r in rows if r["variant"] == variant]
        cells = " | ".join(f"{np.nanmean([r[f'p_{v}'] for r in sel]):.3f}" for v in views)
        lines.append(f"| mean | {variant} | {sum(r['episodes'] for r in sel)} | {cells} |")
    (out / "auc.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
