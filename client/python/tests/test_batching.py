"""Unit tests of the request planner (pure functions, no server)."""

import numpy as np
import pytest

from adapt2reward_client.client import _plan_batches, _Prepared


def _items(frame_counts, pixels=4):
    return [
        _Prepared(np.zeros((n, 1, pixels, 3), dtype=np.uint8), n * pixels * 3 + 64)
        for n in frame_counts
    ]


def test_no_limits_one_batch():
    items = _items([4] * 5)
    batches = _plan_batches(items, fixed_bytes=10, max_trajectories=0, max_frames=0, max_bytes=0)
    assert batches == [range(0, 5)]


def test_split_by_trajectories():
    items = _items([4] * 5)
    batches = _plan_batches(items, fixed_bytes=10, max_trajectories=2, max_frames=0, max_bytes=0)
    assert batches == [range(0, 2), range(2, 4), range(4, 5)]


def test_split_by_frames():
    items = _items([4, 4, 4, 10, 1])
    batches = _plan_batches(items, fixed_bytes=10, max_trajectories=0, max_frames=10, max_bytes=0)
    assert batches == [range(0, 2), range(2, 3), range(3, 4), range(4, 5)]
    assert [i for b in batches for i in b] == list(range(5))


def test_split_by_bytes():
    items = _items([4] * 4)  # 112 bytes each
    batches = _plan_batches(items, fixed_bytes=100, max_trajectories=0, max_frames=0, max_bytes=350)
    assert batches == [range(0, 2), range(2, 4)]


def test_oversized_trajectory_is_a_value_error():
    with pytest.raises(ValueError, match="max_frames_per_request"):
        _plan_batches(_items([11]), fixed_bytes=0, max_trajectories=0, max_frames=10, max_bytes=0)
    with pytest.raises(ValueError, match="bytes"):
        _plan_batches(_items([4]), fixed_bytes=0, max_trajectories=0, max_frames=0, max_bytes=50)


def test_empty():
    assert _plan_batches([], fixed_bytes=0, max_trajectories=1, max_frames=1, max_bytes=1) == []
