import numpy as np
import pytest

from adapt2reward_client import sample_frames, segment_middle_indices


def test_segment_middle_indices_examples():
    assert segment_middle_indices(60, 4) == [7, 22, 37, 52]
    assert segment_middle_indices(1, 4) == [0, 0, 0, 0]
    assert segment_middle_indices(2, 4) == [0, 0, 1, 1]
    assert segment_middle_indices(4, 4) == [0, 1, 2, 3]
    assert segment_middle_indices(5, 4) == [0, 1, 3, 4]
    assert segment_middle_indices(0, 4) == []
    assert segment_middle_indices(60, 0) == []


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 60, 61, 1000])
@pytest.mark.parametrize("t", [1, 2, 3, 4, 8, 16])
def test_segment_middle_indices_properties(n, t):
    idx = segment_middle_indices(n, t)
    assert len(idx) == t
    assert all(0 <= i < n for i in idx)
    assert idx == sorted(idx)
    # The rule, in exact integer arithmetic: floor((2i + 1) * n / (2t)).
    assert idx == [((2 * i + 1) * n) // (2 * t) for i in range(t)]
    # Sampling the sampled frames again keeps them all (n == t gives 0..t-1).
    assert segment_middle_indices(t, t) == list(range(t))


def test_segment_middle_indices_rejects_negative():
    with pytest.raises(ValueError):
        segment_middle_indices(-1, 4)


def test_sample_frames():
    video = np.arange(60 * 2 * 3 * 3, dtype=np.uint8).reshape(60, 2, 3, 3)
    out = sample_frames(video, 4)
    assert out.shape == (4, 2, 3, 3)
    for k, i in enumerate([7, 22, 37, 52]):
        np.testing.assert_array_equal(out[k], video[i])
    assert sample_frames(video[:0], 4).shape == (0, 2, 3, 3)
    assert sample_frames(video[:1], 4).shape == (4, 2, 3, 3)
