"""A server with --max-trajectories 2: the client splits batches and keeps the order."""

from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import assert_scores_close, start_server, stop_server

from adapt2reward_client import RewardClient

POOL_INSTRUCTION = "closing drawer"


@pytest.fixture(scope="module")
def small_server_address(
    model_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    server = start_server(
        model_dir,
        tmp_path_factory.mktemp("server-max2"),
        ["--max-trajectories", "2", "--precision", "f32"],  # compared with the f32 server
    )
    yield server.address
    stop_server(server)


def test_limits_are_advertised(small_server_address: str):
    with RewardClient(small_server_address) as c:
        assert c.info().limits.max_trajectories_per_request == 2


def test_split_requests_keep_order(small_server_address: str, client: RewardClient, make_video):
    videos = [make_video(frames=10 + 7 * i) for i in range(5)]
    unsplit = client.score_with_metadata(POOL_INSTRUCTION, videos)
    assert unsplit.num_requests == 1
    with RewardClient(small_server_address) as small:
        split = small.score_with_metadata(POOL_INSTRUCTION, videos)
    assert split.num_requests == 3
    assert len(split.scores) == 5
    for a, b in zip(split.scores, unsplit.scores, strict=True):
        assert_scores_close(a, b)


def test_server_enforces_its_limit(small_server_address: str, make_video):
    """Bypass the client's splitting: three trajectories in one request are rejected."""
    import grpc

    from adapt2reward_client._proto.adapt2reward.v1 import reward_pb2, reward_pb2_grpc

    video = make_video(frames=4)
    trajectory = reward_pb2.Trajectory(
        packed=reward_pb2.PackedFrames(
            frames=4, height=video.shape[1], width=video.shape[2], rgb8=video.tobytes()
        )
    )
    request = reward_pb2.ScoreRequest(instruction=POOL_INSTRUCTION, trajectories=[trajectory] * 3)
    with grpc.insecure_channel(small_server_address) as channel:
        stub = reward_pb2_grpc.RewardServiceStub(channel)
        with pytest.raises(grpc.RpcError) as excinfo:
            stub.ScoreTrajectories(request, timeout=30)
    assert excinfo.value.code() in (
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
    )


def test_split_stream_batches_keep_order(
    small_server_address: str, client: RewardClient, make_video
):
    videos = [make_video(frames=4 + i) for i in range(5)]
    unsplit = client.score(POOL_INSTRUCTION, videos)
    with RewardClient(small_server_address) as small:
        results = list(small.stream_scores([(POOL_INSTRUCTION, videos), ("opening drawer", [])]))
    assert [r.num_requests for r in results] == [3, 0]
    assert len(results[0].scores) == 5 and results[1].scores == ()
    for a, b in zip(results[0].scores, unsplit, strict=True):
        assert_scores_close(a, b)
