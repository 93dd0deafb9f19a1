import json
from pathlib import Path

import numpy as np
import pytest

from adapt2reward_client import (
    FrameSampling,
    ModelInfo,
    sample_frames,
    sample_indices,
    segment_middle_indices,
)
from adapt2reward_client._proto.adapt2reward.v1 import reward_pb2

# The golden cases written by the Rust engine's sample_indices (repository root, not cwd).
FIXTURE = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "frame_sampling.json"
RULES = [r for r in FrameSampling if r != FrameSampling.UNSPECIFIED]


def test_sampling_reproduces_the_rust_golden_fixture():
    cases = json.loads(FIXTURE.read_text(encoding="utf-8"))
    assert len(cases) >= 3 * 11 * 4
    seen = set()
    for case in cases:
        # The manifest's rule name is the proto value's name without its prefix.
        rule = FrameSampling[case["rule"].upper()]
        got = sample_indices(rule, case["n"], case["t"])
        assert got == case["indices"], case
        seen.add(rule)
    assert seen == set(RULES), "every rule the client knows is in the fixture"


def test_client_rules_mirror_the_proto_enum():
    proto = {v.name: v.number for v in reward_pb2.FrameSampling.DESCRIPTOR.values}
    assert proto == {f"FRAME_SAMPLING_{r.name}": int(r) for r in FrameSampling}


def test_segment_middle_indices_examples():
    assert segment_middle_indices(60, 4) == [7, 22, 37, 52]
    assert segment_middle_indices(1, 4) == [0, 0, 0, 0]
    assert segment_middle_indices(2, 4) == [0, 0, 1, 1]
    assert segment_middle_indices(4, 4) == [0, 1, 2, 3]
    assert segment_middle_indices(5, 4) == [0, 1, 3, 4]
    assert segment_middle_indices(0, 4) == []
    assert segment_middle_indices(60, 0) == []


def test_other_rules_examples():
    assert sample_indices(FrameSampling.SEGMENT_END, 60, 4) == [14, 29, 44, 59]
    assert sample_indices(FrameSampling.SEGMENT_END, 2, 4) == [0, 0, 0, 1]
    assert sample_indices(FrameSampling.SEGMENT_MIDDLE_WITH_LAST, 60, 4) == [9, 29, 49, 59]
    assert sample_indices(FrameSampling.SEGMENT_MIDDLE_WITH_LAST, 60, 1) == [59]
    assert sample_indices(FrameSampling.SEGMENT_END, 0, 4) == []


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 60, 61, 1000])
@pytest.mark.parametrize("t", [1, 2, 3, 4, 8, 16])
def test_sample_indices_properties(rule, n, t):
    idx = sample_indices(rule, n, t)
    assert len(idx) == t
    assert all(0 <= i < n for i in idx)
    assert idx == sorted(idx)
    if rule == FrameSampling.SEGMENT_MIDDLE:
        # The rule, in exact integer arithmetic: floor((2i + 1) * n / (2t)).
        assert idx == [((2 * i + 1) * n) // (2 * t) for i in range(t)]
    else:
        assert idx[-1] == n - 1
    # Sampling the sampled frames again keeps them all (n == t gives 0..t-1).
    assert sample_indices(rule, t, t) == list(range(t))


def test_sample_indices_rejects_bad_arguments():
    with pytest.raises(ValueError):
        segment_middle_indices(-1, 4)
    with pytest.raises(ValueError, match="UNSPECIFIED"):
        sample_indices(FrameSampling.UNSPECIFIED, 60, 4)
    with pytest.raises(ValueError, match="unknown"):
        sample_indices(99, 60, 4)


def test_a_rule_newer_than_the_client_reads_as_unspecified():
    info = ModelInfo.from_proto(reward_pb2.ModelInfo(frames_per_trajectory=4, sampling=99))
    assert info.sampling == FrameSampling.UNSPECIFIED
    info = ModelInfo.from_proto(reward_pb2.ModelInfo(frames_per_trajectory=4, sampling=2))
    assert info.sampling == FrameSampling.SEGMENT_END


def test_the_views_are_read_and_default_to_the_whole_frame():
    info = ModelInfo.from_proto(reward_pb2.ModelInfo(frames_per_trajectory=4, views=[1.0, 0.7]))
    assert info.views == (1.0, 0.7)
    # A server that predates the setting sends none: the whole frame alone.
    assert ModelInfo.from_proto(reward_pb2.ModelInfo(frames_per_trajectory=4)).views == (1.0,)


def test_sample_frames():
    video = np.arange(60 * 2 * 3 * 3, dtype=np.uint8).reshape(60, 2, 3, 3)
    out = sample_frames(video, 4)
    assert out.shape == (4, 2, 3, 3)
    for k, i in enumerate([7, 22, 37, 52]):
        np.testing.assert_array_equal(out[k], video[i])
    assert sample_frames(video[:0], 4).shape == (0, 2, 3, 3)
    assert sample_frames(video[:1], 4).shape == (4, 2, 3, 3)
    end = sample_frames(video, 4, FrameSampling.SEGMENT_END)
    for k, i in enumerate([14, 29, 44, 59]):
        np.testing.assert_array_equal(end[k], video[i])
