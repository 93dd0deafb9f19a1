"""Frame sampling, identical to the server's ``FRAME_SAMPLING_SEGMENT_MIDDLE`` rule.

Frame ``i`` (0-based, ``i < t``) of a trajectory of ``n`` frames is
``floor((2 * i + 1) * n / (2 * t))``: the middle of ``t`` equal segments. Sampling on the client
lets it send only the frames the model looks at; since the rule maps ``n == t`` to
``0, 1, ..., t - 1``, the server then keeps every frame it was sent.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_frames", "segment_middle_indices"]


def segment_middle_indices(n: int, t: int) -> list[int]:
    """Indices of the ``t`` frames chosen from ``n`` frames (empty if ``n == 0`` or ``t == 0``).

    >>> segment_middle_indices(60, 4)
    [7, 22, 37, 52]
    >>> segment_middle_indices(2, 4)
    [0, 0, 1, 1]
    """
    if n < 0 or t < 0:
        raise ValueError(f"n and t must be non-negative, got n={n}, t={t}")
    if n == 0 or t == 0:
        return []
    return [((2 * i + 1) * n) // (2 * t) for i in range(t)]


def sample_frames(video: np.ndarray, t: int) -> np.ndarray:
    """The ``t`` frames of ``video`` (frames along axis 0) chosen by :func:`segment_middle_indices`.

    Returns a new array of shape ``(t, *video.shape[1:])`` (``(0, ...)`` for an empty video).
    """
    if not isinstance(video, np.ndarray):
        raise TypeError(f"video must be a numpy.ndarray, got {type(video).__name__}")
    if video.ndim < 1:
        raise ValueError("video must have at least one dimension (frames)")
    indices = segment_middle_indices(int(video.shape[0]), t)
    return video[np.asarray(indices, dtype=np.intp)]
