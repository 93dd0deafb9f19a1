"""Models with a non-default frame-sampling rule, end to end: ``a2r init-model --frames T
--sampling RULE`` writes it, the server samples by it and reports it, and the client samples
the same frames (or sends all of them where it does not know the rule)."""

from __future__ import annotations

import dataclasses
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    assert_scores_close,
    blank_except,
    find_binary,
    init_tiny_model,
    start_server,
    stop_server,
)

from adapt2reward_client import FrameSampling, RewardClient, sample_indices

INSTRUCTION = "closing drawer"
# (CLI name, proto value, T)
CASES = [
    ("segment-end", FrameSampling.SEGMENT_END, 6),
    ("segment-middle-with-last", FrameSampling.SEGMENT_MIDDLE_WITH_LAST, 4),
]


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def rule_client(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[RewardClient, FrameSampling, int]]:
    name, rule, t = request.param
    out = tmp_path_factory.mktemp(f"model-{name}") / "tiny"
    init_tiny_model(out, seed=7, extra=["--frames", str(t), "--sampling", name])
    server = start_server(out, tmp_path_factory.mktemp(f"server-{name}"))
    try:
        with RewardClient(server.address) as client:
            yield client, rule, t
    finally:
        stop_server(server)


def test_info_reports_the_models_rule_and_t(rule_client):
    client, rule, t = rule_client
    info = client.info()
    assert info.sampling == rule
    assert info.frames_per_trajectory == t


def test_client_sampling_matches_server_sampling(rule_client, make_video):
    client, _, t = rule_client
    for frames in (60, 1, 2, 7):
        video = make_video(frames=frames)
        result = client.score_with_metadata(INSTRUCTION, [video], sample=True)
        assert result.frames_per_trajectory == t
        (raw,) = client.score(INSTRUCTION, [video], sample=False)
        assert_scores_close(result.scores[0], raw)


def test_only_the_rules_frames_count(rule_client, make_video):
    client, rule, t = rule_client
    video = make_video(frames=60)
    keep = sample_indices(rule, 60, t)
    assert keep[-1] == 59
    other = blank_except(video, keep)
    (a,) = client.score(INSTRUCTION, [video], sample=False)
    (b,) = client.score(INSTRUCTION, [other], sample=False)
    assert_scores_close(a, b)
    # Blanking the last frame, which every non-default rule keeps, changes the score.
    last = video.copy()
    last[59] = 255 - last[59]
    (c,) = client.score(INSTRUCTION, [last], sample=False)
    assert abs(c.reward - a.reward) > 1e-6


def test_an_unknown_rule_sends_every_frame(rule_client, make_video):
    client, rule, t = rule_client
    info = client.info()
    unknown = dataclasses.replace(info, sampling=FrameSampling.UNSPECIFIED)
    video = make_video(frames=60)
    sent = RewardClient._prepare(video, "video", info, True).frames
    np.testing.assert_array_equal(sent, video[sample_indices(rule, 60, t)])
    assert RewardClient._prepare(video, "video", unknown, True).num_frames == 60
    (want,) = client.score(INSTRUCTION, [video], sample=True)
    client._info = unknown
    try:
        result = client.score_with_metadata(INSTRUCTION, [video], sample=True)
    finally:
        client._info = info
    assert_scores_close(result.scores[0], want)


def test_cli_rejects_an_unknown_rule(tmp_path: Path):
    cmd = [str(find_binary("a2r")), "init-model", "--tiny", "--out", str(tmp_path / "m")]
    result = subprocess.run(
        [*cmd, "--sampling", "segment-start"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode != 0
    assert "segment-start" in result.stderr and "segment-middle" in result.stderr
    assert not (tmp_path / "m").exists()
