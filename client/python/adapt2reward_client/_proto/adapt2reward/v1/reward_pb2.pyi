from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FrameSampling(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_SAMPLING_UNSPECIFIED: _ClassVar[FrameSampling]
    FRAME_SAMPLING_SEGMENT_MIDDLE: _ClassVar[FrameSampling]
    FRAME_SAMPLING_SEGMENT_END: _ClassVar[FrameSampling]
    FRAME_SAMPLING_SEGMENT_MIDDLE_WITH_LAST: _ClassVar[FrameSampling]

class RewardRule(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REWARD_RULE_UNSPECIFIED: _ClassVar[RewardRule]
    REWARD_RULE_SIMILARITY: _ClassVar[RewardRule]
    REWARD_RULE_SUCCESS_PROBABILITY: _ClassVar[RewardRule]
FRAME_SAMPLING_UNSPECIFIED: FrameSampling
FRAME_SAMPLING_SEGMENT_MIDDLE: FrameSampling
FRAME_SAMPLING_SEGMENT_END: FrameSampling
FRAME_SAMPLING_SEGMENT_MIDDLE_WITH_LAST: FrameSampling
REWARD_RULE_UNSPECIFIED: RewardRule
REWARD_RULE_SIMILARITY: RewardRule
REWARD_RULE_SUCCESS_PROBABILITY: RewardRule

class RawImage(_message.Message):
    __slots__ = ("width", "height", "rgb8")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RGB8_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    rgb8: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., rgb8: _Optional[bytes] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class PackedFrames(_message.Message):
    __slots__ = ("frames", "height", "width", "rgb8")
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    RGB8_FIELD_NUMBER: _ClassVar[int]
    frames: int
    height: int
    width: int
    rgb8: bytes
    def __init__(self, frames: _Optional[int] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., rgb8: _Optional[bytes] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("frames", "packed")
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    PACKED_FIELD_NUMBER: _ClassVar[int]
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    packed: PackedFrames
    def __init__(self, frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., packed: _Optional[_Union[PackedFrames, _Mapping]] = ...) -> None: ...

class ScoreRequest(_message.Message):
    __slots__ = ("instruction", "trajectories", "request_id")
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    instruction: str
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    request_id: str
    def __init__(self, instruction: _Optional[str] = ..., trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., request_id: _Optional[str] = ...) -> None: ...

class TrajectoryScore(_message.Message):
    __slots__ = ("reward", "success_probability", "failure_similarities", "similarity")
    REWARD_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    FAILURE_SIMILARITIES_FIELD_NUMBER: _ClassVar[int]
    SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    reward: float
    success_probability: float
    failure_similarities: _containers.RepeatedScalarFieldContainer[float]
    similarity: float
    def __init__(self, reward: _Optional[float] = ..., success_probability: _Optional[float] = ..., failure_similarities: _Optional[_Iterable[float]] = ..., similarity: _Optional[float] = ...) -> None: ...

class ResponseMetadata(_message.Message):
    __slots__ = ("model_id", "queue_time_us", "compute_time_us", "frames_per_trajectory", "batch_requests", "batch_frames", "batch_unique_frames")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    QUEUE_TIME_US_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_TIME_US_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PER_TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    BATCH_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    BATCH_FRAMES_FIELD_NUMBER: _ClassVar[int]
    BATCH_UNIQUE_FRAMES_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    queue_time_us: int
    compute_time_us: int
    frames_per_trajectory: int
    batch_requests: int
    batch_frames: int
    batch_unique_frames: int
    def __init__(self, model_id: _Optional[str] = ..., queue_time_us: _Optional[int] = ..., compute_time_us: _Optional[int] = ..., frames_per_trajectory: _Optional[int] = ..., batch_requests: _Optional[int] = ..., batch_frames: _Optional[int] = ..., batch_unique_frames: _Optional[int] = ...) -> None: ...

class ScoreResponse(_message.Message):
    __slots__ = ("scores", "metadata", "request_id")
    SCORES_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    scores: _containers.RepeatedCompositeFieldContainer[TrajectoryScore]
    metadata: ResponseMetadata
    request_id: str
    def __init__(self, scores: _Optional[_Iterable[_Union[TrajectoryScore, _Mapping]]] = ..., metadata: _Optional[_Union[ResponseMetadata, _Mapping]] = ..., request_id: _Optional[str] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_message_bytes", "max_trajectories_per_request", "max_frames_per_trajectory", "max_frames_per_request", "max_frame_pixels", "max_frame_side")
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_TRAJECTORIES_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_PER_TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAME_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAME_SIDE_FIELD_NUMBER: _ClassVar[int]
    max_message_bytes: int
    max_trajectories_per_request: int
    max_frames_per_trajectory: int
    max_frames_per_request: int
    max_frame_pixels: int
    max_frame_side: int
    def __init__(self, max_message_bytes: _Optional[int] = ..., max_trajectories_per_request: _Optional[int] = ..., max_frames_per_trajectory: _Optional[int] = ..., max_frames_per_request: _Optional[int] = ..., max_frame_pixels: _Optional[int] = ..., max_frame_side: _Optional[int] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("model_id", "content_hash", "adapter_trained", "frames_per_trajectory", "sampling", "image_width", "image_height", "failure_prompt_instructions", "failure_prompts_per_instruction", "limits", "frame_encoder", "text_encoder", "precision", "reward", "views")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    CONTENT_HASH_FIELD_NUMBER: _ClassVar[int]
    ADAPTER_TRAINED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PER_TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_FIELD_NUMBER: _ClassVar[int]
    IMAGE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    IMAGE_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FAILURE_PROMPT_INSTRUCTIONS_FIELD_NUMBER: _ClassVar[int]
    FAILURE_PROMPTS_PER_INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ENCODER_FIELD_NUMBER: _ClassVar[int]
    TEXT_ENCODER_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    content_hash: str
    adapter_trained: bool
    frames_per_trajectory: int
    sampling: FrameSampling
    image_width: int
    image_height: int
    failure_prompt_instructions: _containers.RepeatedScalarFieldContainer[str]
    failure_prompts_per_instruction: int
    limits: ServerLimits
    frame_encoder: str
    text_encoder: str
    precision: str
    reward: RewardRule
    views: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, model_id: _Optional[str] = ..., content_hash: _Optional[str] = ..., adapter_trained: bool = ..., frames_per_trajectory: _Optional[int] = ..., sampling: _Optional[_Union[FrameSampling, str]] = ..., image_width: _Optional[int] = ..., image_height: _Optional[int] = ..., failure_prompt_instructions: _Optional[_Iterable[str]] = ..., failure_prompts_per_instruction: _Optional[int] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., frame_encoder: _Optional[str] = ..., text_encoder: _Optional[str] = ..., precision: _Optional[str] = ..., reward: _Optional[_Union[RewardRule, str]] = ..., views: _Optional[_Iterable[float]] = ...) -> None: ...
