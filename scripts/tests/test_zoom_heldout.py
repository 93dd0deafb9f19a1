"""Tests of scripts/experiments/zoom_heldout.py's ``--combine``: the AUC tables of the
per-episode mean of several runs' cached scores (two models served in turn: an ensemble)."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))

import zoom_heldout

from adapt2reward_client.episodes import EpisodeWriter

# Episode id -> (success, model A's success probability, model B's).
EPISODES = {
    "ep-s0": (True, 0.9, 0.2),
    "ep-s1": (True, 0.4, 0.9),
    "ep-f0": (False, 0.5, 0.1),
    "ep-f1": (False, 0.3, 0.6),
}


def write_run(run: Path, model_id: str, column: int) -> None:
    run.mkdir(parents=True)
    with (run / "scores.jsonl").open("w") as f:
        for episode_id, row in EPISODES.items():
            p = row[column]
            o = {"id": episode_id, "zoom": 1.0, "model_id": model_id}
            f.write(json.dumps(o | {"reward": p, "success_probability": p}) + "\n")


def test_combine_scores_the_mean_of_the_runs(tmp_path: Path) -> None:
    data = tmp_path / "heldout"
    with EpisodeWriter.create(data) as w:
        for episode_id, (success, _, _) in EPISODES.items():
            frames = np.zeros((4, 6, 8, 3), dtype=np.uint8)
            w.write(
                episode_id,
                frames,
                instruction="closing drawer",
                success=success,
                variant="test1",
                metadata={"task_key": "close_drawer"},
            )
    write_run(tmp_path / "a", "model-a", 1)
    write_run(tmp_path / "b", "model-b", 2)
    out = tmp_path / "ens"
    argv = ["--data", str(data), "--zooms", "1", "--out", str(out)]
    assert zoom_heldout.main([*argv, "--combine", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    (row,) = list(csv.DictReader((out / "auc.csv").open()))
    assert row["episodes"] == "4"
    # Model A alone: successes 0.9, 0.4 against failures 0.5, 0.3 -> 3 of 4 pairs; B alone:
    # 0.2, 0.9 against 0.1, 0.6 -> 3 of 4; the means 0.55, 0.65 against 0.3, 0.45 -> 4 of 4.
    assert float(row["p_zoom1"]) == 1.0
    assert float(row["r_mean"]) == 1.0
    for run in ("a", "b"):
        alone = tmp_path / f"{run}-alone"
        assert zoom_heldout.main([*argv[:-1], str(alone), "--combine", str(tmp_path / run)]) == 0
        (row,) = list(csv.DictReader((alone / "auc.csv").open()))
        assert float(row["p_zoom1"]) == 0.75
    assert "model-a+model-b" in (out / "auc.md").read_text()
