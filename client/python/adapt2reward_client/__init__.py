"""Python client of the adapt2reward reward service (gRPC).

>>> from adapt2reward_client import RewardClient
>>> with RewardClient("127.0.0.1:50051") as client:  # doctest: +SKIP
...     scores = client.score("closing drawer", [video])  # video: uint8 (T, H, W, 3)
"""

from adapt2reward_client.client import (
    DEFAULT_MAX_MESSAGE_BYTES,
    SCORE_FIELDS,
    FrameSampling,
    ModelInfo,
    RetryPolicy,
    RewardClient,
    RewardRule,
    RewardServiceError,
    ScoreResult,
    ServerLimits,
    TrajectoryScore,
)
from adapt2reward_client.sampling import sample_frames, sample_indices, segment_middle_indices

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "SCORE_FIELDS",
    "FrameSampling",
    "ModelInfo",
    "RetryPolicy",
    "RewardClient",
    "RewardRule",
    "RewardServiceError",
    "ScoreResult",
    "ServerLimits",
    "TrajectoryScore",
    "__version__",
    "sample_frames",
    "sample_indices",
    "segment_middle_indices",
]
