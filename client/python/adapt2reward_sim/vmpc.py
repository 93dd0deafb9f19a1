"""Visual model-predictive control with a reward source: from a saved simulator state, sample G
action sequences (random shooting, optional CEM refinement), roll each out from that state,
render only the frames the reward model looks at, score all candidates in batches, execute the
best and report the ground-truth success.

The simulator is anything that implements :class:`PlanningEnv`; the reward sources are the
reward service (through :class:`adapt2reward_client.RewardClient`), a random choice, and an
oracle from the simulator state (a floor and a ceiling for every table).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from adapt2reward_client import SCORE_FIELDS, RewardClient
from adapt2reward_client.sampling import FrameSampling, sample_indices


class PlanningEnv(Protocol):
    """What the planner needs from a simulator."""

    action_dim: int

    def save_state(self) -> Any: ...

    def restore_state(self, state: Any) -> None: ...

    def step(self, action: np.ndarray) -> None: ...

    def render(self) -> np.ndarray: ...

    def success(self) -> bool: ...

    def oracle_score(self) -> float: ...


@runtime_checkable
class BatchRolloutEnv(Protocol):
    """A :class:`PlanningEnv` that can also roll many candidates out at once (MetaWorld's
    tasks through MuJoCo's C rollout): the same frames and outcomes as :func:`rollout` over
    each, faster."""

    def can_rollout_batch(self) -> bool: ...

    def rollout_batch(
        self, state: Any, actions: np.ndarray, frame_ids: Sequence[int], timing: Any = None
    ) -> list[tuple[np.ndarray, float, bool]]: ...


# A reward source scores rendered candidate videos (G, T, H, W, 3) for an instruction; it may
# also look at the candidates' oracle scores (for the oracle source).
RewardSource = Callable[[str, Sequence[np.ndarray], Sequence[float]], np.ndarray]


#: What a planner can maximise of the server's scores (``--reward-field``).
REWARD_FIELDS = SCORE_FIELDS


def server_reward(client: RewardClient, field: str = "reward") -> RewardSource:
    """Rewards from the reward service (the client splits by the server's limits). `field`:
    ``reward`` (the model's reward, by its rule: ``client.info().reward``), ``similarity`` (v·t)
    or ``success_probability`` (where the instruction has a failure-prompt pool; the similarity
    otherwise); see ``TrajectoryScore.field``."""
    if field not in REWARD_FIELDS:
        raise ValueError(f"unknown reward field {field!r}; expected one of {REWARD_FIELDS}")

    def score(
        instruction: str, videos: Sequence[np.ndarray], _oracle: Sequence[float]
    ) -> np.ndarray:
        # The videos already hold only the sampled frames: send them as they are.
        out = client.score(instruction, list(videos), sample=False)
        return np.array([s.field(field) for s in out])

    return score


class StreamingServerReward:
    """The reward service over one ``StreamScores`` call per planning round: the planner hands
    it the candidates' videos in chunks as they are rendered, and the server scores a chunk
    while the next is being simulated. Called as a plain :data:`RewardSource` it sends one
    request, as :func:`server_reward` does."""

    def __init__(self, client: RewardClient, field: str = "reward") -> None:
        self._unary = server_reward(client, field)
        self._client = client
        self._field = field

    def __call__(
        self, instruction: str, videos: Sequence[np.ndarray], oracle: Sequence[float]
    ) -> np.ndarray:
        return self._unary(instruction, videos, oracle)

    def stream(self, instruction: str, chunks: Iterator[list[np.ndarray]]) -> np.ndarray:
        """Rewards of every video of ``chunks``, in order. ``chunks`` is advanced on the calling
        thread (rendering contexts belong to the thread that made them); the answers are read
        on a helper thread while the next chunk is being produced."""
        pending: queue.Queue[list[np.ndarray] | None] = queue.Queue()

        def batches() -> Iterator[tuple[str, list[np.ndarray]]]:
            while (chunk := pending.get()) is not None:
                yield instruction, chunk

        out: list[float] = []
        failure: list[BaseException] = []

        def read() -> None:
            try:
                for result in self._client.stream_scores(batches(), sample=False):
                    out.extend(s.field(self._field) for s in result.scores)
            except BaseException as err:  # re-raised on the calling thread
                failure.append(err)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            for chunk in chunks:
                pending.put(chunk)
        finally:
            pending.put(None)
            reader.join()
        if failure:
            raise failure[0]
        return np.asarray(out, dtype=np.float64)


def random_reward(seed: int) -> RewardSource:
    """A random choice among the candidates (the floor)."""
    rng = np.random.default_rng(seed)

    def score(
        _instruction: str, videos: Sequence[np.ndarray], _oracle: Sequence[float]
    ) -> np.ndarray:
        return rng.random(len(videos))

    return score


def oracle_reward() -> RewardSource:
    """The simulator's own measure of task progress (the ceiling)."""

    def score(
        _instruction: str, _videos: Sequence[np.ndarray], oracle: Sequence[float]
    ) -> np.ndarray:
        return np.asarray(oracle, dtype=np.float64)

    return score


@dataclass
class PlanConfig:
    candidates: int = 300
    frames: int = 60
    steps_per_frame: int = 1
    frames_per_video: int = 4
    sampling: int = int(FrameSampling.SEGMENT_MIDDLE)
    """The served model's frame-sampling rule (``ModelInfo.sampling``): only those frames of
    each candidate are rendered."""
    proposal: str = "uniform"
    """First-round candidates: ``uniform`` (an independent uniform action per frame) or
    ``smooth`` (``proposal_segments`` piecewise-constant uniform actions: directed motions,
    which is what pushing a cup needs)."""
    proposal_segments: int = 6
    render: bool = True
    """Render the candidates' frames (False for reward sources that never look at them:
    random and oracle; the candidates and outcomes are the same)."""
    stream_chunk: int = 0
    """With a :class:`StreamingServerReward`, send the candidates in chunks of this many over
    ``StreamScores`` as they are rendered, so scoring overlaps simulation (0: one request once
    all are rendered)."""
    workers_chunk: int = 0
    """With a :class:`RolloutPool`, candidates per worker task when not streaming (0: the
    candidates split into four tasks per worker)."""
    cem_iterations: int = 0
    cem_elite_fraction: float = 0.1
    action_scale: float = 1.0
    seed: int = 0


@dataclass
class Timing:
    """Seconds spent simulating, rendering and scoring. With streaming, ``scoring`` is the wall
    time of the round not spent simulating or rendering: the wait for the server's answers
    beyond what overlapped the rendering. With a :class:`RolloutPool`, ``simulation`` and
    ``rendering`` are summed over the workers (they overlap in wall time), and a streamed
    round's ``scoring`` is the wait for the last answers after the last candidate arrived."""

    simulation: float = 0.0
    rendering: float = 0.0
    scoring: float = 0.0

    def add(self, other: Timing) -> None:
        self.simulation += other.simulation
        self.rendering += other.rendering
        self.scoring += other.scoring


# The worker process's environment (RolloutPool).
_WORKER_ENV: list[PlanningEnv] = []


def _init_rollout_worker(make_env: Callable[[], PlanningEnv]) -> None:
    _WORKER_ENV.append(make_env())


Chunk = tuple[list[np.ndarray], list[float], list[bool], Timing]
"""A chunk of rolled-out candidates: videos, oracle scores, successes, and the time it took."""


def _roll_chunk(args: tuple[Any, np.ndarray, list[int], int]) -> Chunk:
    state, batch, frame_ids, steps_per_frame = args
    env, t = _WORKER_ENV[0], Timing()
    out = rollout_many(env, state, batch, frame_ids, steps_per_frame, t)
    return [v for v, _, _ in out], [o for _, o, _ in out], [ok for _, _, ok in out], t


class RolloutPool:
    """Candidates rolled out in ``workers`` processes, each with its own environment from
    ``make_env``: a picklable callable (e.g. ``functools.partial(MetaWorldTaskEnv, task,
    variant, scene_seed=s)``) that builds the planner's scene, since a saved state holds the
    physics, not the camera or colours. Chunks come back in order, so results equal a serial
    rollout's. Workers are spawned, not forked: rendering contexts do not survive a fork."""

    def __init__(self, make_env: Callable[[], PlanningEnv], workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        ctx = mp.get_context("spawn")
        self.workers = workers
        self._pool = ctx.Pool(workers, initializer=_init_rollout_worker, initargs=(make_env,))

    def chunks(
        self, state: Any, batches: Sequence[np.ndarray], frame_ids: Sequence[int], steps: int
    ) -> Iterator[Chunk]:
        """The rollouts of each batch of candidates from ``state``, in order, as they finish."""
        args = [(state, b, list(frame_ids), steps) for b in batches]
        return self._pool.imap(_roll_chunk, args)

    def close(self) -> None:
        self._pool.close()
        self._pool.join()

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class RolloutPools:
    """One :class:`RolloutPool` at a time for a sequence of scenes: ``get(key, make_env)``
    returns the pool of ``key``, replacing (and closing) the previous one when the key changes,
    so trials of one scene share their workers. ``workers`` below 2 gives no pool."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._key: object = None
        self._pool: RolloutPool | None = None

    def get(self, key: object, make_env: Callable[[], PlanningEnv]) -> RolloutPool | None:
        if self.workers < 2:
            return None
        if self._pool is None or key != self._key:
            self.close()
            self._pool, self._key = RolloutPool(make_env, self.workers), key
        return self._pool

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


@dataclass
class PlanResult:
    success: bool
    best_reward: float
    rewards: list[float] = field(default_factory=list)
    oracle_of_best: float = 0.0
    timing: Timing = field(default_factory=Timing)
    # Fraction of the first round's candidates that succeed: the expected success of picking
    # one at random, on exactly these candidates (a low-variance random floor).
    candidate_success_rate: float = 0.0


def rollout(
    env: PlanningEnv,
    state: Any,
    actions: np.ndarray,
    frame_ids: Sequence[int],
    steps_per_frame: int,
    timing: Timing | None = None,
) -> tuple[np.ndarray, float, bool]:
    """Restore `state`, play `actions` (frames x steps x dim), render only `frame_ids`."""
    t = timing if timing is not None else Timing()
    t0 = time.perf_counter()
    env.restore_state(state)
    wanted = set(frame_ids)
    frames: dict[int, np.ndarray] = {}
    for f in range(actions.shape[0]):
        for s in range(steps_per_frame):
            env.step(actions[f, s])
        if f in wanted:
            t1 = time.perf_counter()
            t.simulation += t1 - t0
            frames[f] = env.render()
            t0 = time.perf_counter()
            t.rendering += t0 - t1
    video = np.stack([frames[i] for i in frame_ids]) if frame_ids else np.zeros((0, 1, 1, 3))
    oracle, success = env.oracle_score(), env.success()
    t.simulation += time.perf_counter() - t0
    return video, oracle, success


def rollout_many(
    env: PlanningEnv,
    state: Any,
    batch: np.ndarray,
    frame_ids: Sequence[int],
    steps_per_frame: int,
    timing: Timing | None = None,
) -> list[tuple[np.ndarray, float, bool]]:
    """:func:`rollout` of every candidate of ``batch`` (G x frames x steps x dim): at once where
    the env can (:class:`BatchRolloutEnv`), one at a time otherwise."""
    if isinstance(env, BatchRolloutEnv) and env.can_rollout_batch():
        if batch.shape[2] != steps_per_frame:
            raise ValueError(
                f"candidates have {batch.shape[2]} steps per frame, not {steps_per_frame}"
            )
        return env.rollout_batch(state, batch, frame_ids, timing)
    return [rollout(env, state, a, frame_ids, steps_per_frame, timing) for a in batch]


def proposals(rng: np.random.Generator, cfg: PlanConfig, shape: tuple[int, int, int]) -> np.ndarray:
    """The first round's ``cfg.candidates`` action sequences of ``shape`` (see ``proposal``)."""
    s = cfg.action_scale
    if cfg.proposal == "uniform":
        return rng.uniform(-s, s, (cfg.candidates, *shape))
    if cfg.proposal != "smooth":
        raise ValueError(f"unknown proposal {cfg.proposal!r}; expected uniform or smooth")
    k = max(1, min(cfg.proposal_segments, shape[0]))
    blocks = rng.uniform(-s, s, (cfg.candidates, k, *shape[1:]))
    return blocks[:, (np.arange(shape[0]) * k) // shape[0]]


def cem_fit(elite: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian a CEM round samples its next candidates from: the elites' mean and their
    standard deviation plus 1e-3 (so it never collapses to a point)."""
    return elite.mean(axis=0), elite.std(axis=0) + 1e-3


def plan_and_execute(
    env: PlanningEnv,
    instruction: str,
    reward: RewardSource,
    cfg: PlanConfig,
    pool: RolloutPool | None = None,
) -> PlanResult:
    """One visual-MPC trial from the environment's current state; with ``pool`` the candidates
    are rolled out in its worker processes (same results), the chosen one here."""
    rng = np.random.default_rng(cfg.seed)
    state = env.save_state()
    frame_ids = sample_indices(cfg.sampling, cfg.frames, cfg.frames_per_video)
    render_ids = frame_ids if cfg.render else []
    shape = (cfg.frames, cfg.steps_per_frame, env.action_dim)
    mean = np.zeros(shape)
    std = np.full(shape, cfg.action_scale)
    best_actions: np.ndarray | None = None
    best_reward = -np.inf
    all_rewards: list[float] = []
    timing = Timing()
    first_round_success = 0.0
    # The current round's candidates' oracle scores and outcomes, filled as they are rolled out.
    oracles: list[float] = []
    wins: list[bool] = []

    def roll(batch: np.ndarray) -> list[np.ndarray]:
        out = []
        for v, o, ok in rollout_many(env, state, batch, render_ids, cfg.steps_per_frame, timing):
            out.append(v)
            oracles.append(o)
            wins.append(ok)
        return out

    # The time the last chunk of a pooled, streamed round arrived.
    last_chunk = [0.0]

    def pooled(cands: np.ndarray, chunk: int) -> Iterator[list[np.ndarray]]:
        """The candidates rolled out by ``pool`` in chunks of ``chunk``, in order."""
        assert pool is not None
        batches = [cands[s : s + chunk] for s in range(0, len(cands), chunk)]
        for videos, o, ok, t in pool.chunks(state, batches, render_ids, cfg.steps_per_frame):
            oracles.extend(o)
            wins.extend(ok)
            timing.add(t)
            last_chunk[0] = time.perf_counter()
            yield videos

    for it in range(cfg.cem_iterations + 1):
        if it == 0:
            cands = proposals(rng, cfg, shape)
        else:
            cands = rng.normal(mean, std, (cfg.candidates, *shape))
        cands = np.clip(cands, -1.0, 1.0)
        oracles.clear()
        wins.clear()

        streamed = isinstance(reward, StreamingServerReward) and cfg.render
        if cfg.stream_chunk > 0 and streamed and pool is not None:
            r = reward.stream(instruction, pooled(cands, cfg.stream_chunk))
            timing.scoring += max(0.0, time.perf_counter() - last_chunk[0])
        elif cfg.stream_chunk > 0 and streamed:
            chunk = cfg.stream_chunk
            before = timing.simulation + timing.rendering
            t0 = time.perf_counter()
            chunks = (roll(cands[s : s + chunk]) for s in range(0, len(cands), chunk))
            r = reward.stream(instruction, chunks)
            wall = time.perf_counter() - t0
            produced = timing.simulation + timing.rendering - before
            timing.scoring += max(0.0, wall - produced)
        else:
            if pool is not None:
                chunk = cfg.workers_chunk or -(-len(cands) // (4 * pool.workers))
                videos = [v for part in pooled(cands, max(1, chunk)) for v in part]
            else:
                videos = roll(cands)
            t0 = time.perf_counter()
            r = np.asarray(reward(instruction, videos, oracles), dtype=np.float64)
            timing.scoring += time.perf_counter() - t0
        if it == 0:
            first_round_success = float(np.mean(wins))
        all_rewards = r.tolist()
        k = int(np.argmax(r))
        if r[k] > best_reward:
            best_reward, best_actions = float(r[k]), cands[k]
        elite = cands[np.argsort(-r)[: max(1, int(cfg.cem_elite_fraction * len(cands)))]]
        mean, std = cem_fit(elite)
    assert best_actions is not None
    _, oracle, success = rollout(env, state, best_actions, [], cfg.steps_per_frame, timing)
    return PlanResult(
        success=success,
        best_reward=best_reward,
        rewards=all_rewards,
        oracle_of_best=oracle,
        timing=timing,
        candidate_success_rate=first_round_success,
    )
