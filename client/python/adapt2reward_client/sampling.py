"""Frame sampling, identical to the server's: the model's rule (``ModelInfo.sampling``) and T.

Frame ``i`` (0-based, ``i < t``) of a trajectory of ``n`` frames is, by rule:

* ``SEGMENT_MIDDLE``: ``floor((2 * i + 1) * n / (2 * t))``, the middle of ``t`` equal segments;
* ``SEGMENT_END``: ``max(floor((i + 1) * n / t) - 1, 0)``, the last frame of each of ``t`` equal
  segments (the clamp only acts when ``n < t``), so the final frame ``n - 1`` is always included;
* ``SEGMENT_MIDDLE_WITH_LAST``: ``floor((2 * i + 1) * (n - 1) / (2 * (t - 1)))`` for
  ``i < t - 1`` (the middles of ``t - 1`` equal segments of the first ``n - 1`` frames), then
  the final frame ``n - 1``.

The Rust engine's ``sample_indices`` is the reference; ``tests/fixtures/frame_sampling.json`` at
the repository root holds its golden cases, which this module reproduces. Sampling on the client
lets it send only the frames the model looks at; since every rule maps ``n == t`` to
``0, 1, ..., t - 1``, the server then keeps every frame it was sent.
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["FrameSampling", "sample_frames", "sample_indices", "segment_middle_indices"]


class FrameSampling(enum.IntEnum):
    """How the model's frames are chosen from a trajectory (mirrors the proto enum)."""

    #: No rule reported (or one newer than this client): send every frame.
    UNSPECIFIED = 0
    #: Frame ``i`` of ``T`` is ``floor((2i + 1) * n / (2T))``.
    SEGMENT_MIDDLE = 1
    #: Frame ``i`` of ``T`` is ``max(floor((i + 1) * n / T) - 1, 0)``.
    SEGMENT_END = 2
    #: ``T - 1`` segment middles of the first ``n - 1`` frames, then frame ``n - 1``.
    SEGMENT_MIDDLE_WITH_LAST = 3


def sample_indices(rule: FrameSampling | int, n: int, t: int) -> list[int]:
    """Indices of the ``t`` frames ``rule`` picks from ``n`` frames (empty if ``n`` or ``t`` is 0).

    >>> sample_indices(FrameSampling.SEGMENT_MIDDLE, 60, 4)
    [7, 22, 37, 52]
    >>> sample_indices(FrameSampling.SEGMENT_END, 60, 4)
    [14, 29, 44, 59]
    >>> sample_indices(FrameSampling.SEGMENT_MIDDLE_WITH_LAST, 60, 4)
    [9, 29, 49, 59]

    Raises:
        ValueError: a negative ``n`` or ``t``, or a rule this client does not know (including
            ``UNSPECIFIED``: send every frame instead).
    """
    if n < 0 or t < 0:
        raise ValueError(f"n and t must be non-negative, got n={n}, t={t}")
    try:
        rule = FrameSampling(int(rule))
    except ValueError:
        raise ValueError(f"unknown frame sampling rule {rule!r}") from None
    if rule == FrameSampling.UNSPECIFIED:
        raise ValueError("frame sampling rule UNSPECIFIED: send every frame instead")
    if n == 0 or t == 0:
        return []
    if rule == FrameSampling.SEGMENT_MIDDLE:
        return [((2 * i + 1) * n) // (2 * t) for i in range(t)]
    if rule == FrameSampling.SEGMENT_END:
        return [max((i + 1) * n // t - 1, 0) for i in range(t)]
    m, head = t - 1, n - 1
    return [((2 * i + 1) * head) // (2 * m) for i in range(m)] + [n - 1]


def segment_middle_indices(n: int, t: int) -> list[int]:
    """:func:`sample_indices` with ``SEGMENT_MIDDLE`` (the default rule).

    >>> segment_middle_indices(2, 4)
    [0, 0, 1, 1]
    """
    return sample_indices(FrameSampling.SEGMENT_MIDDLE, n, t)


def sample_frames(
    video: np.ndarray, t: int, rule: FrameSampling | int = FrameSampling.SEGMENT_MIDDLE
) -> np.ndarray:
    """The ``t`` frames of ``video`` (frames along axis 0) chosen by :func:`sample_indices`.

    Returns a new array of shape ``(t, *video.shape[1:])`` (``(0, ...)`` for an empty video).
    """
    if not isinstance(video, np.ndarray):
        raise TypeError(f"video must be a numpy.ndarray, got {type(video).__name__}")
    if video.ndim < 1:
        raise ValueError("video must have at least one dimension (frames)")
    indices = sample_indices(rule, int(video.shape[0]), t)
    return video[np.asarray(indices, dtype=np.intp)]
