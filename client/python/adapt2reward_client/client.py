"""A synchronous client for the adapt2reward ``RewardService`` (gRPC)."""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from adapt2reward_client._proto.adapt2reward.v1 import reward_pb2, reward_pb2_grpc
from adapt2reward_client.sampling import FrameSampling, sample_frames

_log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "FrameSampling",
    "ModelInfo",
    "RewardClient",
    "RewardServiceError",
    "ScoreResult",
    "ServerLimits",
    "TrajectoryScore",
]

#: Default gRPC send/receive limit of the client's channel (256 MiB).
DEFAULT_MAX_MESSAGE_BYTES = 256 * 1024 * 1024
# gRPC channel arguments are C ints.
_GRPC_MAX_INT = 2**31 - 1
# Bytes a packed trajectory may add to a request beyond its RGB8 data: the PackedFrames fields
# (three uint32 varints and the bytes' tag and length), its Trajectory and ScoreRequest framing.
_TRAJECTORY_OVERHEAD_BYTES = 64
# Bytes a request may add beyond instruction and trajectories (tags, request_id, slack).
_REQUEST_OVERHEAD_BYTES = 1024


class RewardServiceError(RuntimeError, grpc.RpcError):
    """A failed call to the reward service.

    ``code`` is the gRPC status code's name (e.g. ``"INVALID_ARGUMENT"``), ``details`` the
    server's message and ``status_code`` the :class:`grpc.StatusCode` where there is one. It is
    also a :class:`grpc.RpcError`, so code that catches those keeps working.
    """

    def __init__(self, code: str, details: str, status_code: grpc.StatusCode | None = None) -> None:
        super().__init__(f"{code}: {details}")
        self.code: str = code
        self.details: str = details
        self.status_code: grpc.StatusCode | None = status_code

    @classmethod
    def from_rpc_error(cls, err: grpc.RpcError) -> RewardServiceError:
        code_fn = getattr(err, "code", None)
        details_fn = getattr(err, "details", None)
        status = code_fn() if callable(code_fn) else None
        details = details_fn() if callable(details_fn) else None
        if not isinstance(status, grpc.StatusCode):
            status = grpc.StatusCode.UNKNOWN
        return cls(status.name, details if details is not None else str(err), status)

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.code, self.details, self.status_code))


class RewardRule(enum.IntEnum):
    """Which score a model serves as its reward (mirrors the proto enum)."""

    #: No rule reported (an older server: the similarity) or one newer than this client.
    UNSPECIFIED = 0
    #: The cosine similarity of video and instruction features, in [-1, 1].
    SIMILARITY = 1
    #: The success probability, in [0, 1] (the similarity where the instruction has no pool).
    SUCCESS_PROBABILITY = 2


@dataclass(frozen=True)
class ServerLimits:
    """The server's request limits (``ServerLimits`` in the proto). Zero means "not set"."""

    max_message_bytes: int
    max_trajectories_per_request: int
    max_frames_per_trajectory: int
    max_frames_per_request: int
    max_frame_pixels: int
    max_frame_side: int

    @classmethod
    def from_proto(cls, msg: reward_pb2.ServerLimits) -> ServerLimits:
        return cls(
            max_message_bytes=int(msg.max_message_bytes),
            max_trajectories_per_request=int(msg.max_trajectories_per_request),
            max_frames_per_trajectory=int(msg.max_frames_per_trajectory),
            max_frames_per_request=int(msg.max_frames_per_request),
            max_frame_pixels=int(msg.max_frame_pixels),
            max_frame_side=int(msg.max_frame_side),
        )


@dataclass(frozen=True)
class ModelInfo:
    """The served model and the server's limits (``ModelInfo`` in the proto)."""

    model_id: str
    content_hash: str
    adapter_trained: bool
    frames_per_trajectory: int
    sampling: FrameSampling
    image_width: int
    image_height: int
    failure_prompt_instructions: tuple[str, ...]
    failure_prompts_per_instruction: int
    limits: ServerLimits
    frame_encoder: str
    text_encoder: str
    #: The frame encoder's arithmetic on this server: "f32" or "bf16" ("" from older servers).
    precision: str = ""
    #: Which score ``TrajectoryScore.reward`` is (``UNSPECIFIED`` from older servers: the
    #: similarity).
    reward: RewardRule = RewardRule.UNSPECIFIED
    #: Test-time views: the central fractions of each frame (1.0 = whole) every trajectory is
    #: scored at, its scores the means over them (``(1.0,)`` from older servers).
    views: tuple[float, ...] = (1.0,)

    @classmethod
    def from_proto(cls, msg: reward_pb2.ModelInfo) -> ModelInfo:
        try:
            sampling = FrameSampling(int(msg.sampling))
        except ValueError:  # a rule newer than this client
            sampling = FrameSampling.UNSPECIFIED
        try:
            reward = RewardRule(int(msg.reward))
        except ValueError:  # a rule newer than this client
            reward = RewardRule.UNSPECIFIED
        return cls(
            model_id=msg.model_id,
            content_hash=msg.content_hash,
            adapter_trained=bool(msg.adapter_trained),
            frames_per_trajectory=int(msg.frames_per_trajectory),
            sampling=sampling,
            image_width=int(msg.image_width),
            image_height=int(msg.image_height),
            failure_prompt_instructions=tuple(msg.failure_prompt_instructions),
            failure_prompts_per_instruction=int(msg.failure_prompts_per_instruction),
            limits=ServerLimits.from_proto(msg.limits),
            frame_encoder=msg.frame_encoder,
            text_encoder=msg.text_encoder,
            precision=msg.precision,
            reward=reward,
            views=tuple(float(v) for v in msg.views) or (1.0,),
        )


#: The scores :meth:`TrajectoryScore.field` reads: what planners and RL loops may maximise.
SCORE_FIELDS = ("reward", "similarity", "success_probability")


@dataclass(frozen=True)
class TrajectoryScore:
    """The score of one trajectory.

    ``reward`` is the model's reward, the score its rule (``ModelInfo.reward``) names;
    ``similarity`` the cosine similarity of video and instruction features, in [-1, 1].
    ``success_probability`` and ``failure_similarities`` are set only where the instruction has
    a failure-prompt pool (``None`` and ``()`` otherwise).
    """

    reward: float
    success_probability: float | None
    failure_similarities: tuple[float, ...]
    similarity: float = 0.0

    def field(self, name: str) -> float:
        """The score ``name`` (one of ``SCORE_FIELDS``): the reward, the similarity, or the
        success probability, which is the reward (the similarity, under every rule) where the
        instruction has no pool."""
        if name not in SCORE_FIELDS:
            raise ValueError(f"unknown reward field {name!r}; expected one of {SCORE_FIELDS}")
        if name == "similarity":
            return float(self.similarity)
        p = self.success_probability
        return float(p) if name == "success_probability" and p is not None else float(self.reward)

    @classmethod
    def from_proto(cls, msg: reward_pb2.TrajectoryScore) -> TrajectoryScore:
        return cls(
            reward=float(msg.reward),
            success_probability=(
                float(msg.success_probability) if msg.HasField("success_probability") else None
            ),
            failure_similarities=tuple(float(x) for x in msg.failure_similarities),
            similarity=float(msg.similarity),
        )


@dataclass(frozen=True)
class ScoreResult:
    """Scores in request order, with the response metadata.

    Where the videos were split into several requests, ``queue_time_us`` and
    ``compute_time_us`` are summed over them and ``num_requests`` says how many were sent.
    """

    scores: tuple[TrajectoryScore, ...]
    model_id: str
    queue_time_us: int
    compute_time_us: int
    frames_per_trajectory: int
    num_requests: int


@dataclass(frozen=True)
class _Prepared:
    """A validated trajectory, ready to pack: frames to send and its size on the wire."""

    frames: np.ndarray
    wire_bytes: int

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def to_proto(self) -> reward_pb2.Trajectory:
        t, h, w, _ = self.frames.shape
        return reward_pb2.Trajectory(
            packed=reward_pb2.PackedFrames(
                frames=t, height=h, width=w, rgb8=self.frames.tobytes(order="C")
            )
        )


def _validate_video(video: object, where: str) -> np.ndarray:
    if not isinstance(video, np.ndarray):
        raise TypeError(
            f"{where} must be a numpy.ndarray of dtype uint8 and shape (T, H, W, 3), "
            f"got {type(video).__name__}"
        )
    if video.dtype != np.uint8:
        raise ValueError(
            f"{where} must have dtype uint8 (RGB, 0..255), got {video.dtype}; for floats in "
            "[0, 1] use (video * 255).round().clip(0, 255).astype(np.uint8)"
        )
    if video.ndim != 4 or video.shape[3] != 3:
        hint = " (a single frame? add a frame axis)" if video.ndim == 3 else ""
        raise ValueError(
            f"{where} must have shape (T, H, W, 3) (frames, height, width, RGB), "
            f"got {tuple(video.shape)}{hint}"
        )
    if 0 in video.shape[:3]:
        raise ValueError(
            f"{where} must have at least one frame of at least 1x1 pixels, got {tuple(video.shape)}"
        )
    return video


def _plan_batches(
    prepared: Sequence[_Prepared],
    *,
    fixed_bytes: int,
    max_trajectories: int,
    max_frames: int,
    max_bytes: int,
) -> list[range]:
    """Split ``prepared`` greedily, in order, into runs that fit every limit (0 = no limit).

    Raises ValueError for a trajectory that does not fit into a request on its own.
    """
    batches: list[range] = []
    start = 0
    count = frames = 0
    size = fixed_bytes
    for i, item in enumerate(prepared):
        if max_frames and item.num_frames > max_frames:
            raise ValueError(
                f"videos[{i}] sends {item.num_frames} frames, more than the server's "
                f"max_frames_per_request ({max_frames})"
            )
        if max_bytes and fixed_bytes + item.wire_bytes > max_bytes:
            raise ValueError(
                f"videos[{i}] needs about {item.wire_bytes} bytes, more than a request may hold "
                f"({max_bytes} bytes after headroom); sample it (sample=True), downscale it or "
                "raise the client's max_message_bytes"
            )
        fits = (
            (not max_trajectories or count + 1 <= max_trajectories)
            and (not max_frames or frames + item.num_frames <= max_frames)
            and (not max_bytes or size + item.wire_bytes <= max_bytes)
        )
        if count and not fits:
            batches.append(range(start, i))
            start, count, frames, size = i, 0, 0, fixed_bytes
        count += 1
        frames += item.num_frames
        size += item.wire_bytes
    if count:
        batches.append(range(start, len(prepared)))
    return batches


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of idempotent calls (``GetModelInfo``, ``ScoreTrajectories``, health checks) while
    the server cannot be reached (``UNAVAILABLE``: restarting, not yet listening, connection
    lost): up to ``attempts`` tries in all, sleeping ``initial_backoff`` seconds after the first
    failure and ``multiplier`` times longer after each next one, at most ``max_backoff``.
    ``RetryPolicy(attempts=1)`` turns retries off. Other errors are never retried: bad input
    stays bad, and a full server (``RESOURCE_EXHAUSTED``) is the caller's to pace."""

    attempts: int = 5
    initial_backoff: float = 0.2
    max_backoff: float = 3.0
    multiplier: float = 2.0

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"attempts must be at least 1, got {self.attempts}")
        if self.initial_backoff < 0 or self.max_backoff < 0 or self.multiplier < 1:
            raise ValueError("backoffs must be >= 0 and the multiplier >= 1")

    def delays(self) -> Iterator[float]:
        """The sleeps between attempts (``attempts - 1`` of them)."""
        delay = self.initial_backoff
        for _ in range(self.attempts - 1):
            yield min(delay, self.max_backoff)
            delay *= self.multiplier


_T = TypeVar("_T")


class RewardClient:
    """Client of an adapt2reward server.

    Args:
        address: ``host:port`` of the server (any gRPC target string).
        timeout: deadline of each RPC in seconds (``None``: no deadline).
        max_message_bytes: the channel's send/receive limit (default 256 MiB). Batches are also
            split to stay under it.
        credentials: channel credentials for TLS; an insecure channel where ``None``.
        retry: how idempotent calls are retried while the server is unreachable
            (:class:`RetryPolicy`; default 5 attempts, 0.2 s backoff doubling to 3 s).
        token: a bearer token sent with every call, for servers with access control
            (``--auth-tokens-file`` / ``A2R_AUTH_TOKENS``).

    The client is thread-safe (gRPC channels are); use it as a context manager or call
    :meth:`close`.
    """

    def __init__(
        self,
        address: str,
        timeout: float | None = 60.0,
        max_message_bytes: int | None = None,
        *,
        credentials: grpc.ChannelCredentials | None = None,
        retry: RetryPolicy | None = None,
        token: str | None = None,
    ) -> None:
        self.retry = retry if retry is not None else RetryPolicy()
        # `authorization: Bearer …` with every call, for servers with access control.
        self._metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token.strip()}"),) if token else ()
        )
        if max_message_bytes is None:
            max_message_bytes = DEFAULT_MAX_MESSAGE_BYTES
        if max_message_bytes <= 0:
            raise ValueError(f"max_message_bytes must be positive, got {max_message_bytes}")
        self.address = address
        self.timeout = timeout
        self.max_message_bytes = min(int(max_message_bytes), _GRPC_MAX_INT)
        options = [
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.max_receive_message_length", self.max_message_bytes),
            # Reconnect quickly after a server restart instead of backing off up to 2 minutes.
            ("grpc.max_reconnect_backoff_ms", 5000),
        ]
        if credentials is None:
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            self._channel = grpc.secure_channel(address, credentials, options=options)
        self._stub = reward_pb2_grpc.RewardServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._info: ModelInfo | None = None
        self._info_lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------

    def close(self) -> None:
        """Close the channel. Calls in flight are cancelled."""
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RewardClient(address={self.address!r}, timeout={self.timeout!r})"

    def _call(self, what: str, call: Callable[[], _T]) -> _T:
        """Runs an idempotent call, retried on UNAVAILABLE by ``self.retry``."""
        delays = self.retry.delays()
        while True:
            try:
                return call()
            except grpc.RpcError as err:
                error = RewardServiceError.from_rpc_error(err)
                delay = next(delays, None)
                if error.status_code != grpc.StatusCode.UNAVAILABLE or delay is None:
                    raise error from err
                _log.info("%s: %s; retrying in %.2f s", what, error, delay)
                time.sleep(delay)

    # -- health and model info -------------------------------------------------------------

    def health(self, service: str = "") -> str:
        """The server's health status name: ``"SERVING"``, ``"NOT_SERVING"``, ..."""
        request = health_pb2.HealthCheckRequest(service=service)
        resp = self._call(
            "health",
            lambda: self._health.Check(request, timeout=self.timeout, metadata=self._metadata),
        )
        return str(health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status))

    def wait_for_health(self, timeout: float = 60.0, service: str = "") -> None:
        """Poll the gRPC health service until ``service`` is ``SERVING``.

        Connection failures (``UNAVAILABLE``), deadlines, ``NOT_FOUND`` and non-serving statuses
        are retried until ``timeout`` seconds have passed; then :class:`TimeoutError` is raised.
        Other errors raise :class:`RewardServiceError` at once.
        """
        deadline = time.monotonic() + timeout
        request = health_pb2.HealthCheckRequest(service=service)
        retried = {
            grpc.StatusCode.UNAVAILABLE,
            grpc.StatusCode.DEADLINE_EXCEEDED,
            grpc.StatusCode.NOT_FOUND,
        }
        last = "no answer"
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(
                    f"server at {self.address} not SERVING within {timeout} s (last: {last})"
                )
            try:
                resp = self._health.Check(
                    request,
                    timeout=min(remaining, 5.0),
                    wait_for_ready=True,
                    metadata=self._metadata,
                )
                status = str(health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status))
                if status == "SERVING":
                    return
                last = f"status {status}"
            except grpc.RpcError as err:
                error = RewardServiceError.from_rpc_error(err)
                if error.status_code not in retried:
                    raise error from err
                last = str(error)
            time.sleep(max(0.0, min(0.1, deadline - time.monotonic())))

    def info(self, refresh: bool = False) -> ModelInfo:
        """The model and the server's limits, fetched once and cached (``refresh`` refetches)."""
        with self._info_lock:
            if self._info is None or refresh:
                msg = self._call(
                    "GetModelInfo",
                    lambda: self._stub.GetModelInfo(
                        reward_pb2.GetModelInfoRequest(),
                        timeout=self.timeout,
                        metadata=self._metadata,
                    ),
                )
                self._info = ModelInfo.from_proto(msg)
            return self._info

    # -- scoring ---------------------------------------------------------------------------

    def score(
        self, instruction: str, videos: Sequence[np.ndarray], sample: bool = True
    ) -> list[TrajectoryScore]:
        """Score ``videos`` (each uint8 ``(T, H, W, 3)``) against ``instruction``, in order.

        See :meth:`score_with_metadata`.
        """
        return list(self.score_with_metadata(instruction, videos, sample=sample).scores)

    def score_with_metadata(
        self, instruction: str, videos: Sequence[np.ndarray], sample: bool = True
    ) -> ScoreResult:
        """Score ``videos`` against ``instruction``; scores come back in the order of ``videos``.

        With ``sample=True`` the model's ``frames_per_trajectory`` frames are chosen on the
        client by the model's rule (``info().sampling``, see
        :func:`~adapt2reward_client.sampling.sample_indices`) and only those are sent; with
        ``sample=False``, or where the server reports no rule this client knows, every frame is
        sent and the server samples. The result is the same. Videos are split into as many
        requests as the server's limits (:meth:`info`) need. An empty ``videos`` gives an empty
        result without a request.

        Raises:
            TypeError, ValueError: bad arguments (checked before anything is sent).
            RewardServiceError: the server rejected a request or could not be reached.
        """
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
        videos = list(videos)
        model = self.info()
        prepared = [
            self._prepare(_validate_video(video, f"videos[{i}]"), f"videos[{i}]", model, sample)
            for i, video in enumerate(videos)
        ]
        if not prepared:
            return ScoreResult((), model.model_id, 0, 0, model.frames_per_trajectory, 0)
        batches = self._plan(instruction, prepared, model)
        scores: list[TrajectoryScore] = []
        model_id = ""
        queue_us = compute_us = 0
        frames_per_trajectory = model.frames_per_trajectory
        for batch in batches:
            request = reward_pb2.ScoreRequest(
                instruction=instruction, trajectories=[prepared[i].to_proto() for i in batch]
            )
            resp = self._call(
                "ScoreTrajectories",
                lambda request=request: self._stub.ScoreTrajectories(
                    request, timeout=self.timeout, metadata=self._metadata
                ),
            )
            scores.extend(_scores_of(resp, len(batch)))
            model_id = model_id or resp.metadata.model_id
            queue_us += int(resp.metadata.queue_time_us)
            compute_us += int(resp.metadata.compute_time_us)
            if resp.metadata.frames_per_trajectory:
                frames_per_trajectory = int(resp.metadata.frames_per_trajectory)
        return ScoreResult(
            tuple(scores),
            model_id or model.model_id,
            queue_us,
            compute_us,
            frames_per_trajectory,
            len(batches),
        )

    def stream_scores(
        self,
        batches: Iterable[tuple[str, Sequence[np.ndarray]]],
        sample: bool = True,
        timeout: float | None = None,
    ) -> Iterator[ScoreResult]:
        """Score a stream of ``(instruction, videos)`` batches over one ``StreamScores`` call.

        Yields one :class:`ScoreResult` per batch, in order. ``batches`` is consumed lazily (a
        planner may produce the next batch after reading a result). Batches larger than the
        server's limits are split into several stream messages and their answers joined.
        ``timeout`` is the deadline of the whole stream (default: none).

        A bad batch ends the stream: a client-side check raises its TypeError/ValueError (after
        the results of the batches before it), a server-side one :class:`RewardServiceError`.
        """
        model = self.info()
        # For each batch, in order: the number of trajectories of each of its stream messages.
        # None marks the end of the requests.
        plan: queue.Queue[list[int] | None] = queue.Queue()
        failure: list[BaseException] = []

        def requests() -> Iterator[reward_pb2.ScoreRequest]:
            try:
                for number, (instruction, videos) in enumerate(batches):
                    if not isinstance(instruction, str):
                        raise TypeError(
                            f"batch {number}: instruction must be a str, "
                            f"got {type(instruction).__name__}"
                        )
                    prepared = [
                        self._prepare(
                            _validate_video(video, f"batch {number}: videos[{i}]"),
                            f"batch {number}: videos[{i}]",
                            model,
                            sample,
                        )
                        for i, video in enumerate(videos)
                    ]
                    # An empty batch is answered here, as by score(): no message.
                    runs = self._plan(instruction, prepared, model)
                    plan.put([len(run) for run in runs])
                    for run in runs:
                        yield reward_pb2.ScoreRequest(
                            instruction=instruction,
                            trajectories=[prepared[i].to_proto() for i in run],
                            request_id=str(number),
                        )
            except Exception as exc:  # raised on the reading side, in order
                failure.append(exc)
            finally:
                plan.put(None)

        call = self._stub.StreamScores(requests(), timeout=timeout, metadata=self._metadata)
        try:
            while True:
                try:
                    sizes = plan.get(timeout=0.05)
                except queue.Empty:
                    if call.done() and plan.empty():
                        # The call ended before the requests did: surface its status.
                        for _ in call:
                            pass
                        raise RewardServiceError(
                            "INTERNAL", "the stream ended before every batch was sent"
                        ) from None
                    continue
                if sizes is None:
                    break
                parts: list[reward_pb2.ScoreResponse] = []
                for size in sizes:
                    try:
                        resp = next(call)
                    except StopIteration:
                        raise RewardServiceError(
                            "INTERNAL", "the server ended the stream before answering every batch"
                        ) from None
                    _scores_of(resp, size)  # checks the count
                    parts.append(resp)
                yield _join(parts, model)
            if failure:
                raise failure[0]
            for _ in call:  # the end of the stream, so that a final error status is not lost
                raise RewardServiceError("INTERNAL", "the server sent more answers than batches")
        except RewardServiceError:
            raise
        except grpc.RpcError as err:
            raise RewardServiceError.from_rpc_error(err) from err
        finally:
            call.cancel()

    # -- helpers ---------------------------------------------------------------------------

    def _plan(
        self, instruction: str, prepared: Sequence[_Prepared], model: ModelInfo
    ) -> list[range]:
        return _plan_batches(
            prepared,
            fixed_bytes=len(instruction.encode("utf-8")) + _REQUEST_OVERHEAD_BYTES,
            max_trajectories=model.limits.max_trajectories_per_request,
            max_frames=model.limits.max_frames_per_request,
            max_bytes=self._request_byte_budget(model),
        )

    def _request_byte_budget(self, model: ModelInfo) -> int:
        """Largest request to send: the smaller of server and client limits, less headroom."""
        limit = self.max_message_bytes
        if model.limits.max_message_bytes:
            limit = min(limit, model.limits.max_message_bytes)
        headroom = 4096 + limit // 64  # protobuf framing, HTTP/2 and rounding, with margin
        return max(1, limit - headroom)

    @staticmethod
    def _prepare(video: np.ndarray, where: str, model: ModelInfo, sample: bool) -> _Prepared:
        t = model.frames_per_trajectory
        # A rule newer than this client reads as UNSPECIFIED (ModelInfo.from_proto): send all.
        if sample and t > 0 and model.sampling != FrameSampling.UNSPECIFIED:
            video = sample_frames(video, t, model.sampling)
        limit = model.limits.max_frames_per_trajectory
        if limit and video.shape[0] > limit:
            raise ValueError(
                f"{where} has {video.shape[0]} frames, more than the server's "
                f"max_frames_per_trajectory ({limit}); use sample=True or subsample it"
            )
        return _Prepared(video, int(video.nbytes) + _TRAJECTORY_OVERHEAD_BYTES)


def _scores_of(resp: reward_pb2.ScoreResponse, expected: int) -> list[TrajectoryScore]:
    if len(resp.scores) != expected:
        raise RewardServiceError(
            "INTERNAL", f"the server returned {len(resp.scores)} scores for {expected} trajectories"
        )
    return [TrajectoryScore.from_proto(s) for s in resp.scores]


def _join(parts: Sequence[reward_pb2.ScoreResponse], model: ModelInfo) -> ScoreResult:
    scores: list[TrajectoryScore] = []
    for part in parts:
        scores.extend(TrajectoryScore.from_proto(s) for s in part.scores)
    model_id = next((p.metadata.model_id for p in parts if p.metadata.model_id), model.model_id)
    fpt = next(
        (p.metadata.frames_per_trajectory for p in parts if p.metadata.frames_per_trajectory),
        model.frames_per_trajectory,
    )
    return ScoreResult(
        tuple(scores),
        model_id,
        sum(int(p.metadata.queue_time_us) for p in parts),
        sum(int(p.metadata.compute_time_us) for p in parts),
        int(fpt),
        len(parts),
    )
