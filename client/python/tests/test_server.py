"""End-to-end tests of the client against the real a2r-server on a tiny random model."""

import math
import shutil
import socket
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from helpers import assert_scores_close, blank_except, run_a2r, start_server, stop_server

from adapt2reward_client import (
    FrameSampling,
    ModelInfo,
    RewardClient,
    RewardRule,
    RewardServiceError,
    ScoreResult,
)

POOL_INSTRUCTION = "closing drawer"
NO_POOL_INSTRUCTION = "stack the red block on the blue block"


def test_health(client: RewardClient):
    assert client.health() == "SERVING"


def test_info(client: RewardClient):
    info = client.info()
    assert isinstance(info, ModelInfo)
    assert info is client.info(), "info() is cached"
    assert info.frames_per_trajectory == 4
    assert info.sampling == FrameSampling.SEGMENT_MIDDLE
    assert info.reward == RewardRule.SIMILARITY
    assert info.model_id
    assert info.content_hash
    assert info.image_width > 0 and info.image_height > 0
    assert POOL_INSTRUCTION in info.failure_prompt_instructions
    assert "opening drawer" in info.failure_prompt_instructions
    assert info.failure_prompts_per_instruction == 3
    limits = info.limits
    assert limits.max_message_bytes > 0
    assert limits.max_trajectories_per_request > 0
    assert limits.max_frames_per_trajectory > 0
    assert limits.max_frames_per_request > 0
    assert limits.max_frame_pixels > 0
    assert limits.max_frame_side > 0
    refreshed = client.info(refresh=True)
    assert refreshed == info


def test_score_pool_instruction(client: RewardClient, make_video):
    result = client.score_with_metadata(POOL_INSTRUCTION, [make_video()])
    assert isinstance(result, ScoreResult)
    assert len(result.scores) == 1
    assert result.num_requests == 1
    assert result.model_id == client.info().model_id
    assert result.frames_per_trajectory == 4
    assert result.queue_time_us >= 0 and result.compute_time_us >= 0
    (score,) = result.scores
    assert math.isfinite(score.reward)
    assert -1.0 <= score.reward <= 1.0
    assert score.similarity == score.reward, "the similarity model's reward is the similarity"
    assert score.success_probability is not None
    assert 0.0 <= score.success_probability <= 1.0
    assert len(score.failure_similarities) == 3
    for s in score.failure_similarities:
        assert math.isfinite(s) and -1.0 - 1e-6 <= s <= 1.0 + 1e-6


def test_score_instruction_without_pool(client: RewardClient, make_video):
    (score,) = client.score(NO_POOL_INSTRUCTION, [make_video()])
    assert math.isfinite(score.reward) and -1.0 <= score.reward <= 1.0
    assert score.similarity == score.reward
    assert score.success_probability is None
    assert score.failure_similarities == ()


def test_scores_come_back_in_order(client: RewardClient, make_video):
    videos = [make_video(), make_video(frames=17), make_video(frames=4, height=64, width=96)]
    together = client.score(POOL_INSTRUCTION, videos)
    assert len(together) == 3
    for video, score in zip(videos, together, strict=True):
        (alone,) = client.score(POOL_INSTRUCTION, [video])
        assert_scores_close(score, alone)


def test_reward_depends_on_video_content(client: RewardClient, make_video):
    """Different videos get different rewards (else the order and sampling checks prove nothing).

    Even an untrained, randomly initialised model must look at the pixels.
    """
    videos = [
        make_video(frames=4),
        make_video(frames=4),
        np.zeros((4, 120, 180, 3), dtype=np.uint8),
        np.full((4, 120, 180, 3), 255, dtype=np.uint8),
    ]
    rewards = [s.reward for s in client.score(POOL_INSTRUCTION, videos)]
    assert len({round(r, 6) for r in rewards}) == len(videos), (
        f"rewards do not depend on the video: {rewards}"
    )


def test_client_sampling_matches_server_sampling(client: RewardClient, make_video):
    for frames in (60, 1, 2, 7):
        video = make_video(frames=frames)
        (sampled,) = client.score(POOL_INSTRUCTION, [video], sample=True)
        (raw,) = client.score(POOL_INSTRUCTION, [video], sample=False)
        assert_scores_close(sampled, raw)


def test_sampling_keeps_only_segment_middles(client: RewardClient, make_video):
    """Frames outside the sampled indices do not change the score."""
    video = make_video(frames=60)
    other = blank_except(video, [7, 22, 37, 52])
    (a,) = client.score(POOL_INSTRUCTION, [video], sample=False)
    (b,) = client.score(POOL_INSTRUCTION, [other], sample=False)
    assert_scores_close(a, b)


def test_empty_instruction_is_invalid_argument(client: RewardClient, make_video):
    with pytest.raises(RewardServiceError) as excinfo:
        client.score("", [make_video(frames=4)])
    err = excinfo.value
    assert err.code == "INVALID_ARGUMENT"
    assert err.status_code == grpc.StatusCode.INVALID_ARGUMENT
    assert "instruction" in err.details.lower()
    assert isinstance(err, RuntimeError)
    assert isinstance(err, grpc.RpcError)


def test_bad_videos_are_rejected_client_side(client: RewardClient, make_video):
    video = make_video(frames=4)
    with pytest.raises(ValueError, match="uint8"):
        client.score(POOL_INSTRUCTION, [video.astype(np.float32) / 255.0])
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        client.score(POOL_INSTRUCTION, [video[0]])
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        client.score(POOL_INSTRUCTION, [video[..., :1]])
    with pytest.raises(ValueError, match="at least one frame"):
        client.score(POOL_INSTRUCTION, [video[:0]])
    with pytest.raises(TypeError):
        client.score(POOL_INSTRUCTION, [video.tolist()])  # type: ignore[list-item]


def test_no_videos_no_request(client: RewardClient):
    result = client.score_with_metadata(POOL_INSTRUCTION, [])
    assert result.scores == () and result.num_requests == 0


def test_non_contiguous_video(client: RewardClient, make_video):
    video = make_video(frames=8, height=64, width=64)
    view = video[:, ::2, ::2, :]  # strided, not C-contiguous
    (a,) = client.score(POOL_INSTRUCTION, [view])
    (b,) = client.score(POOL_INSTRUCTION, [np.ascontiguousarray(view)])
    assert_scores_close(a, b, tol=0.0)


def test_stream_scores_matches_unary(client: RewardClient, make_video):
    batches = [
        (POOL_INSTRUCTION, [make_video(), make_video(frames=9)]),
        ("opening drawer", [make_video(frames=4)]),
        (NO_POOL_INSTRUCTION, []),  # answered by the client, no message
        (NO_POOL_INSTRUCTION, [make_video(frames=30)]),
    ]
    results = list(client.stream_scores(batches))
    assert len(results) == len(batches)
    for (instruction, videos), result in zip(batches, results, strict=True):
        unary = client.score(instruction, videos)
        assert len(result.scores) == len(videos)
        for a, b in zip(result.scores, unary, strict=True):
            assert_scores_close(a, b)


def test_stream_bad_batch_ends_stream(client: RewardClient, make_video):
    batches = [(POOL_INSTRUCTION, [make_video(frames=4)]), ("", [make_video(frames=4)])]
    stream = client.stream_scores(batches)
    first = next(stream)
    assert len(first.scores) == 1
    with pytest.raises(RewardServiceError) as excinfo:
        next(stream)
    assert excinfo.value.code == "INVALID_ARGUMENT"


def test_wait_for_health_times_out_without_server():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # Nothing listens on the port now.
    with RewardClient(f"127.0.0.1:{port}", timeout=2.0) as c:
        start = time.monotonic()
        with pytest.raises(TimeoutError):
            c.wait_for_health(timeout=1.0)
        assert time.monotonic() - start < 10.0
        with pytest.raises(RewardServiceError) as excinfo:
            c.health()
        assert excinfo.value.code == "UNAVAILABLE"


def test_a_success_probability_model_serves_it_as_the_reward(
    model_dir: Path, client: RewardClient, make_video, tmp_path: Path
):
    """``a2r set-reward`` on a copy of the session's model: its server says so and its rewards
    are the success probabilities the similarity model computes for the same videos."""
    copy = tmp_path / "model"
    shutil.copytree(model_dir, copy)
    run_a2r(["set-reward", "--model-dir", str(copy), "--reward", "success-probability"])
    server = start_server(copy, tmp_path / "server", ["--precision", "f32"])
    try:
        with RewardClient(server.address) as other:
            assert other.info().reward == RewardRule.SUCCESS_PROBABILITY
            videos = [make_video(), make_video(frames=9)]
            theirs = other.score(POOL_INSTRUCTION, videos)
            ours = client.score(POOL_INSTRUCTION, videos)
            for a, b in zip(theirs, ours, strict=True):
                assert b.success_probability is not None
                assert a.reward == b.success_probability
                assert a.similarity == b.similarity == b.reward
            (unpooled,) = other.score(NO_POOL_INSTRUCTION, videos[:1])
            assert unpooled.success_probability is None
            assert unpooled.reward == unpooled.similarity
    finally:
        stop_server(server)
