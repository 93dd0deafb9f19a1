"""Randomised scenes and the camera sweep's pieces on the real simulator: camera-relative task
directions, the held-out band, reversible scene switches, visibility from segmentation, hard
cup failures, the sweep's cells and AUC."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.metaworld import collect, sweep
from adapt2reward_sim.metaworld.appearance import (
    HELDOUT_AZIMUTH_BAND,
    NAMED_LIGHTINGS,
    CameraMargin,
    azimuth_offset,
    camera_at,
    in_heldout_band,
    oriented_task,
    random_scene,
)
from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.metaworld.tasks import CupMoved, get_task
from adapt2reward_sim.metaworld.variants import TRAIN_CAMERA, SceneVariant, make_variant

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import init_tiny_model, start_server, stop_server


def test_oriented_task_follows_the_camera_axes() -> None:
    task = get_task("push_cup_left_to_right")
    assert oriented_task(task, TRAIN_CAMERA) is task
    for off in (-120.0, -30.0, 45.0, 90.0, 120.0):
        cam = camera_at(off, -40.0, 1.3)
        crit = oriented_task(task, cam).criterion
        assert isinstance(crit, CupMoved)
        # "Left to right" is the camera's own image-right direction on the table.
        assert np.allclose(crit.direction, cam.right_xy(), atol=1e-5), (off, crit.direction)
    away = oriented_task(get_task("push_cup_away"), camera_at(90.0, -40.0, 1.3)).criterion
    assert isinstance(away, CupMoved)
    assert np.allclose(away.direction, camera_at(90.0, -40.0, 1.3).forward_xy(), atol=1e-5)
    # Tasks without a direction are unchanged.
    drawer = get_task("close_drawer")
    assert oriented_task(drawer, camera_at(60.0, -20.0, 1.0)) == drawer


def test_random_scenes_are_deterministic_and_never_in_the_heldout_band() -> None:
    assert random_scene(7) == random_scene(7)
    offsets = []
    colour_seeds = set()
    for seed in range(400):
        sc = random_scene(seed)
        cam = sc.variant.camera
        offsets.append(azimuth_offset(cam))
        assert not in_heldout_band(cam), (seed, azimuth_offset(cam))
        assert -65.0 <= cam.elevation <= -15.0 and 0.8 <= cam.distance <= 1.8
        if sc.colour_seed is not None:
            colour_seeds.add(sc.colour_seed)
    # The test variants' colour schemes (scene seeds 0-2) are never drawn.
    assert not colour_seeds & {0, 1, 2}
    lo, hi = HELDOUT_AZIMUTH_BAND
    assert min(offsets) < -100 and max(offsets) > 100
    assert any(o < lo for o in offsets) and any(o > hi for o in offsets)


def test_a_camera_margin_widens_the_range_and_none_reproduces_the_scenes() -> None:
    # No margin draws exactly the scenes the committed models were trained on.
    assert all(random_scene(s, CameraMargin()) == random_scene(s) for s in range(50))
    margin = CameraMargin.parse("20,10,0.1")
    assert np.allclose(margin.ranges(), ((-140.0, 140.0), (-75.0, -5.0), (0.7, 1.9)))
    outside = 0
    for seed in range(400):
        cam = random_scene(seed, margin).variant.camera
        az = azimuth_offset(cam)
        assert not in_heldout_band(cam), (seed, az)
        assert -140.0 <= az <= 140.0 and -75.0 <= cam.elevation <= -5.0
        assert 0.7 - 1e-9 <= cam.distance <= 1.9 + 1e-9
        outside += abs(az) > 120 or cam.elevation > -15 or cam.elevation < -65
    # About 0.4 of the widened range lies outside the sweep's own (1/6 of the azimuths,
    # 0.29 of the elevations): those cameras are drawn.
    assert 120 < outside < 205, outside
    with pytest.raises(ValueError, match="AZ,EL,DIST"):
        CameraMargin.parse("20,10")


def test_set_scene_switches_and_undoes_appearance() -> None:
    env = MetaWorldTaskEnv("close_drawer", "train")
    env.reset(3)
    base = env.render()
    sc = random_scene(11)
    env.set_scene(sc.variant, NAMED_LIGHTINGS["warm"])
    env.reset(3)
    other = env.render()
    assert np.abs(other.astype(int) - base.astype(int)).mean() > 10
    # Back to the training scene: the same image as a fresh env's.
    env.set_scene(make_variant("train"))
    env.reset(3)
    assert np.array_equal(env.render(), base)
    env.close()


def test_object_pixels_sees_occlusion_from_the_simulator() -> None:
    env = MetaWorldTaskEnv("push_cup_away", "train")
    env.reset(0)
    seen = env.object_pixels()
    assert seen > 50
    # Looking at the table from below it: the cup is hidden by the table top.
    env.set_scene(SceneVariant(name="x", camera=replace(TRAIN_CAMERA, elevation=25.0)))  # type: ignore[arg-type]
    env.reset(0)
    assert env.object_pixels() < seen // 4
    env.close()


def test_cup_hard_failures_are_labelled_by_the_criterion() -> None:
    task = get_task("push_cup_left_to_right")
    assert collect.kinds_for(task)[-3:] == ("wrong_direction", "short_push", "high_push")
    assert collect.kinds_for(get_task("close_drawer")) == collect.KINDS
    collect._init(task.key, "train", 0)
    n = len(collect.CUP_PUSH_KINDS)
    results = {}
    for kind in ("wrong_direction", "short_push"):
        i = collect.CUP_PUSH_KINDS.index(kind) + n  # the second attempt of that kind
        a = collect.attempt(i, 0, ())
        assert a.kind == kind
        results[kind] = a
    crit = task.criterion
    assert isinstance(crit, CupMoved)
    for a in results.values():
        v = a.values
        assert a.success == (v["along"] >= crit.min_distance and v["upright"] >= 0.9)
    # Pushed the other way: the cup moved, but not along the instruction's direction.
    assert results["wrong_direction"].values["along"] < crit.min_distance
    assert (
        results["wrong_direction"].values["lateral"]
        + abs(results["wrong_direction"].values["along"])
        > 0.02
    )
    assert results["short_push"].values["along"] < 0.08  # less than the expert's own push


def test_sweep_cells_and_auc() -> None:
    cells = sweep.cells()
    names = [c.name for c in cells]
    assert len(set(names)) == len(names)
    cams = [c for c in cells if c.kind == "camera"]
    assert {c.azimuth_offset for c in cams} == set(sweep.AZIMUTHS)
    assert max(b - a for a, b in zip(sweep.AZIMUTHS, sweep.AZIMUTHS[1:], strict=False)) <= 30
    assert {c.elevation for c in cams} == set(sweep.ELEVATIONS)
    assert any(c.heldout_band() for c in cams) and not all(c.heldout_band() for c in cams)
    assert {c.kind for c in cells} == {"camera", "distance", "colours", "lighting"}
    assert sweep.roc_auc([1, 2, 3], [0, 0.5]) == 1.0
    assert sweep.roc_auc([0, 0.5], [1, 2, 3]) == 0.0
    assert sweep.roc_auc([1.0], [1.0]) == 0.5
    assert math.isnan(sweep.roc_auc([], [1.0]))


def test_sweep_report_counts_cells_at_the_target_by_reward_and_success_probability(
    tmp_path: Path,
) -> None:
    def row(task: str, cell: str, kind: str, r: float, p: float, band: bool = False) -> dict:
        return {
            "task": task, "instruction": task, "cell": cell, "kind": kind,
            "azimuth_offset": 0, "elevation": -40, "distance": 1.3, "heldout_band": band,
            "successes": 8, "failures": 8, "late_changes": 0, "auc_reward": r,
            "auc_success_probability": p, "mean_reward_success": 0.5, "mean_reward_failure": 0.2,
        }  # fmt: skip

    rows = [
        row("close_drawer", "a", "camera", 0.95, 0.85),
        row("close_drawer", "b", "camera", 0.70, 0.92, band=True),
        row("close_drawer", "c", "distance", 0.90, math.nan),
        row("close_drawer", "d", "lighting", 0.10, 0.10),
        row("push_cup_away", "a", "camera", 0.81, 0.79),
    ]
    s = sweep.summary(rows)
    drawer, cup = s["close_drawer"], s["push_cup_away"]
    # Drawer target 0.90: cameras a and c reach it by reward; by probability b only (c: n/a).
    assert (drawer["at_target"], drawer["p_at_target"], drawer["cells"]) == (2, 1, 3)
    assert drawer["camera_min"] == 0.70 and abs(drawer["p_camera_mean"] - 0.885) < 1e-9
    assert drawer["appearance_mean"] == 0.10 and drawer["band_mean"] == 0.70
    # The cups' target is 0.80.
    assert (cup["at_target"], cup["p_at_target"]) == (1, 0)
    # The report recomputes the summary from a run's auc.csv (older run.json summaries lack it).
    run = tmp_path / "run"
    run.mkdir()
    sweep.write_run(rows, {"label": "m", "model_id": "m", "rule": "segment_middle"}, run)
    meta = json.loads((run / "run.json").read_text())
    del meta["summary"]["close_drawer"]["p_at_target"]
    (run / "run.json").write_text(json.dumps(meta))
    assert sweep.read_auc_csv(run / "auc.csv")[1]["heldout_band"] is True
    assert sweep.main(["report", "--runs", str(run), "--out", str(tmp_path / "rep")]) == 0
    table = (tmp_path / "rep" / "sweep_summary.md").read_text()
    # Rows without intervals (runs scored before them) count no cell as surely below: n/a.
    row_md = "| m | closing drawer | 0.850 | 0.700 | 2 | n/a | 0.700 | 0.100 | 3 | 0.885 | 0.850"
    assert row_md + " | 1 | n/a |" in table


def test_sweep_intervals_say_which_cells_are_below_the_target_beyond_their_sampling_error() -> None:
    # Every pair ordered: the AUC is 1 and exact.
    assert sweep.auc_interval(list(range(10, 18)), list(range(8))) == (1.0, 1.0)
    assert all(math.isnan(v) for v in sweep.auc_interval([1.0], [0.0, 2.0]))
    # Successes and failures interleaved: AUC near 0.5. With 16 + 16 episodes the interval's
    # upper bound is under the cups' 0.80; with 2 + 2 the same AUC is within sampling error.
    big = sweep.auc_interval([2.0 * i for i in range(16)], [2.0 * i + 1 for i in range(16)])
    small = sweep.auc_interval([0.0, 2.0], [1.0, 3.0])
    assert big[0] < 0.47 < big[1] < 0.80, big
    assert small[1] > 0.80, small
    # DeLong's variance against a bootstrap of the same cell (the half-width is 1.96 SE).
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1.0, 1.0, 16), rng.normal(0.0, 1.0, 16)
    lo, hi = sweep.auc_interval(list(pos), list(neg))
    boot = [
        sweep.roc_auc(list(rng.choice(pos, 16)), list(rng.choice(neg, 16))) for _ in range(2000)
    ]
    assert abs((hi - lo) / (2 * 1.959964) - float(np.std(boot))) < 0.01

    def row(cell: str, auc: float, hi: float, p_hi: float) -> dict:
        return {
            "task": "push_cup_away", "cell": cell, "kind": "camera", "heldout_band": False,
            "auc_reward": auc, "auc_success_probability": auc, "auc_reward_hi95": hi,
            "auc_success_probability_hi95": p_hi,
        }  # fmt: skip

    rows = [row("a", 0.60, 0.79, 0.81), row("b", 0.70, 0.95, 0.70), row("c", 0.95, 1.0, 1.0)]
    s = sweep.summary(rows)["push_cup_away"]
    # Two cells under the cups' 0.80, one of them surely by each score.
    assert (s["at_target"], s["below_target"], s["p_below_target"]) == (1, 1, 1)


def test_sweep_first_per_class_keeps_the_smaller_sweeps_episodes() -> None:
    from types import SimpleNamespace

    recs = [SimpleNamespace(id=f"t-c-{i:06d}", success=i % 3 == 0) for i in range(12)]
    items = [(r, {"reward": float(i)}) for i, r in enumerate(reversed(recs))]
    kept = sweep.first_per_class(items, 2)
    assert [r.id for r, _ in kept] == ["t-c-000000", "t-c-000003", "t-c-000001", "t-c-000002"]
    assert sweep.first_per_class(items, None) is items


def test_sweep_collect_is_balanced_visible_and_resumable(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    argv = ["collect", "--out", str(out), "--tasks", "close_drawer", "--per-class", "2"]
    argv += ["--workers", "2", "--cells", "cam_azm030_elm040", "light_dim"]
    assert sweep.main(argv) == 0
    ds = EpisodeDataset.open(out)
    recs = list(ds.records)
    assert len(recs) == 8
    for cell in ("cam_azm030_elm040", "light_dim"):
        mine = [r for r in recs if r.variant == cell]
        assert sum(r.success for r in mine) == 2 and sum(not r.success for r in mine) == 2
    r = recs[0]
    assert r.metadata["frames_after_action"] == list(sweep.STORED_FRAMES)
    assert len(r.metadata["success_at_stored_frames"]) == len(sweep.STORED_FRAMES)
    assert r.metadata["success_at_stored_frames"][-1] == r.success
    assert ds.load_frames(r).shape == (8, 120, 180, 3)
    # A rerun finds everything done and adds nothing.
    assert sweep.main(argv) == 0
    assert len(EpisodeDataset.open(out).records) == 8
    lines = (out / "cells.jsonl").read_text().splitlines()
    assert len(lines) == 2


@pytest.mark.parametrize("cell", ["cam_azm120_elm065"])
def test_sweep_skips_cells_where_the_object_is_hidden(tmp_path: Path, cell: str) -> None:
    out = tmp_path / "sweep"
    argv = ["collect", "--out", str(out), "--tasks", "push_cup_left_to_right", "--per-class", "1"]
    assert sweep.main([*argv, "--workers", "1", "--cells", cell]) == 0
    info = (out / "cells.jsonl").read_text()
    assert '"visible": false' in info
    assert len(EpisodeDataset.open(out).records) == 0


def test_sweep_score_caches_scores_and_writes_its_tables(tmp_path: Path) -> None:
    data = tmp_path / "sweep"
    argv = ["collect", "--out", str(data), "--tasks", "close_drawer", "--per-class", "2"]
    assert sweep.main([*argv, "--workers", "1", "--cells", "light_dim"]) == 0
    model = init_tiny_model(tmp_path / "tiny")
    server = start_server(model, tmp_path / "server")
    try:
        out = tmp_path / "scored"
        score = ["score", "--data", str(data), "--addr", server.address, "--out", str(out)]
        assert sweep.main(score) == 0
        lines = (out / "scores.jsonl").read_text().splitlines()
        assert len(lines) == 4
        # A rerun scores nothing again: every episode's score is cached for this model.
        assert sweep.main(score) == 0
        assert (out / "scores.jsonl").read_text().splitlines() == lines
        rows = (out / "auc.csv").read_text().splitlines()
        assert len(rows) == 2 and "light_dim" in rows[1]
        assert (out / "auc.png").stat().st_size > 0 and (out / "auc.md").is_file()
    finally:
        stop_server(server)
