"""Tests of scripts/experiments/edge_cells.py (a sweep run against a baseline on the edge and
inner camera cells) and merge_episodes.py's ``--in-sweep-range`` filter."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))

import edge_cells
from merge_episodes import in_sweep_range

from adapt2reward_client.episodes import EpisodeRecord

FIELDS = ["task", "cell", "kind", "azimuth_offset", "elevation", "distance", "heldout_band"]
FIELDS += ["auc_reward", "auc_success_probability"]


def write_run(run: Path, aucs: dict[tuple[float, float, float], float]) -> None:
    run.mkdir(parents=True)
    with (run / "auc.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for (az, el, dist), auc in aucs.items():
            cell = f"az{az:+.0f}_el{el:.0f}_d{dist}"
            values = ["close_drawer", cell, "camera", az, el, dist, False, auc, auc]
            w.writerow(dict(zip(FIELDS, values, strict=True)))
        # Appearance cells are not camera cells: left out.
        values = ["close_drawer", "light", "appearance", 0, -40, 1.3, False, 0, 0]
        w.writerow(dict(zip(FIELDS, values, strict=True)))


def test_edge_and_inner_cells_are_split_and_compared(tmp_path: Path) -> None:
    # Edge: ±120°, -15°, -65°, or a distance cell; the rest inner.
    base = {(120, -40, 1.3): 0.6, (0, -15, 1.3): 0.7, (60, -40, 0.8): 0.8, (30, -40, 1.3): 0.9}
    run = {(120, -40, 1.3): 0.9, (0, -15, 1.3): 0.8, (60, -40, 0.8): 0.7, (30, -40, 1.3): 0.95}
    write_run(tmp_path / "base", base)
    write_run(tmp_path / "run", run)
    b = edge_cells.camera_cells(tmp_path / "base", "auc_success_probability")
    assert sorted(edge for edge, _ in b.values()) == [False, True, True, True]
    rows = {
        (r["task"], r["cells"]): r
        for r in edge_cells.compare(
            b, edge_cells.camera_cells(tmp_path / "run", "auc_success_probability")
        )
    }
    edge = rows[("all", "edge")]
    assert edge["n"] == 3 and (edge["rose"], edge["fell"]) == (2, 1)
    assert edge["base_mean"] == pytest.approx(0.7) and edge["run_mean"] == pytest.approx(0.8)
    assert edge["mean_change"] == pytest.approx(0.1)
    inner = rows[("close_drawer", "inner")]
    assert inner["n"] == 1 and inner["mean_change"] == pytest.approx(0.05)


def test_runs_without_shared_cells_are_refused(tmp_path: Path) -> None:
    write_run(tmp_path / "a", {(0, -40, 1.3): 0.5})
    write_run(tmp_path / "b", {(30, -40, 1.3): 0.5})
    col = "auc_success_probability"
    with pytest.raises(SystemExit, match="share no camera cells"):
        edge_cells.compare(
            edge_cells.camera_cells(tmp_path / "a", col),
            edge_cells.camera_cells(tmp_path / "b", col),
        )


def record(scene: dict[str, float] | None) -> EpisodeRecord:
    meta = {"scene": scene} if scene is not None else {}
    return EpisodeRecord(
        "e", "closing drawer", True, "scripted", "randomized", 0, 4, 8, 8, "p", meta
    )


def test_in_sweep_range_keeps_cameras_within_the_sweeps_range_and_unrecorded_scenes() -> None:
    inside = {"azimuth_offset": -120.0, "elevation": -65.0, "distance": 1.8}
    assert in_sweep_range(record(inside))
    assert in_sweep_range(record(None))  # the training camera's episodes record no scene
    for key, value in (("azimuth_offset", 130.0), ("elevation", -10.0), ("distance", 0.7)):
        assert not in_sweep_range(record({**inside, key: value})), key
