"""The camera sweep's score cache and its combination of runs (``metaworld.sweep``): which
cached lines a run reuses, and the per-episode means that ``sweep combine`` scores."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from adapt2reward_sim.metaworld import sweep


def _line(**kw: object) -> dict[str, object]:
    base: dict[str, object] = {"id": "e", "model_id": "m", "rule": "segment_middle"}
    return {**base, **kw}


def test_cached_scores_match_by_model_settings_rule_and_zoom() -> None:
    match = sweep.score_matches
    assert match(_line(content_hash="h", zoom=0.7), "m", "h", "segment_middle", 0.7)
    # Another setting of the same model (e.g. its views): its content hash differs.
    assert not match(_line(content_hash="other"), "m", "h", "segment_middle", 1.0)
    assert not match(_line(content_hash="h"), "other", "h", "segment_middle", 1.0)
    assert not match(_line(content_hash="h"), "m", "h", "segment_end", 1.0)
    assert not match(_line(content_hash="h", zoom=0.7), "m", "h", "segment_middle", 1.0)
    # Lines written before the hash and the zoom were recorded: the whole frame, by model id.
    assert match(_line(), "m", "h", "segment_middle", 1.0)
    assert not match(_line(), "m", "h", "segment_middle", 0.7)
    # A run that records no hash (older run.json) takes any hash of its model.
    assert match(_line(content_hash="h"), "m", None, "segment_middle", 1.0)


def test_combined_scores_are_the_per_episode_means(tmp_path: Path) -> None:
    runs = []
    for k, (zoom, rewards) in enumerate([(1.0, [0.2, 0.6, 0.9]), (0.7, [0.4, 0.2])]):
        run = tmp_path / f"run{k}"
        run.mkdir()
        meta = {"model_id": "m", "content_hash": "h", "rule": "segment_middle", "zoom": zoom}
        (run / "run.json").write_text(json.dumps({**meta, "label": f"z{zoom}"}))
        lines = [
            {**meta, "id": f"e{i}", "reward": r, "success_probability": r / 2}
            for i, r in enumerate(rewards)
        ]
        # A line of another setting of the model, never read.
        lines.append({**meta, "content_hash": "x", "id": "e0", "reward": 9.0})
        (run / "scores.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
        runs.append(sweep.read_scores(run))
    assert runs[0]["e0"]["reward"] == 0.2
    mean = sweep.mean_scores(runs)
    assert sorted(mean) == ["e0", "e1"]  # only episodes every run scored
    np.testing.assert_allclose(mean["e0"]["reward"], 0.3)
    np.testing.assert_allclose(mean["e1"]["success_probability"], 0.2)


def test_centre_crop_cuts_the_middle() -> None:
    frames = np.arange(2 * 120 * 180 * 3, dtype=np.uint32).reshape(2, 120, 180, 3)
    out = sweep.centre_crop(frames, 0.7)
    assert out.shape == (2, 84, 126, 3)  # the Rust views' crop of 180x120 at 0.7 (src/views.rs)
    np.testing.assert_array_equal(out, frames[:, 18:102, 27:153])
    assert sweep.centre_crop(frames, 1.0) is frames
