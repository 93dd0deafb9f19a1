"""``python -m adapt2reward_sim.metaworld.collect``: robot episodes for training, in the
dataset format of docs/datasets.md: the images after each of the 60 actions, or with
``--frames-per-segment M`` only M frames in each of the model's T segments (the frames training
can sample; ``M = 3, T = 4`` stores 12 frames whose segment middles are exactly the frames the
visual-MPC loop renders).

Successes come from the scripted expert with uniform action noise in [-0.03, 0.03] and from
random action sequences; failures from random exploration and from near-successes (a very noisy
expert, a truncated expert, an expert that gets there and undoes it). Every episode's label is
the ground-truth criterion, never how it was generated. Episodes are kept until the requested
numbers of successes and failures are reached (balanced); attempt i is seeded from (seed, i),
so a rerun into the same directory resumes where it stopped. One environment per worker process.
Attempts are first played without rendering (physics is ~10x cheaper than drawing); only the ones
kept are replayed, deterministically, with the frames rendered.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from adapt2reward_client.episodes import EpisodeWriter

from .. import collection
from ..collection import collect_balanced, open_writer, resume
from .appearance import CameraMargin, Lighting, oriented_task, random_scene
from .env import MetaWorldTaskEnv
from .tasks import CupPushExpert, TaskSpec, get_task
from .variants import VARIANTS, SceneVariant

KINDS = ("scripted", "random", "noisy_expert", "truncated_expert", "undo_expert")
PLANNER = "planner"
"""What a visual-MPC plan proposes (``vmpc.proposals``, ``uniform``): an independent uniform
action in [-1, 1] per frame. Not among the default kinds; asked for with ``--kinds planner``, so
that the reward also learns to rank the candidates a planner will ask it about."""
CUP_PUSH_KINDS = (*KINDS, "wrong_direction", "short_push", "high_push")
"""Cup-pushing tasks add hard near-successes: the cup pushed another way (90° to 180° off),
not far enough, or pushed high so that it may tip. Labels stay the criterion's."""
SOURCE = {
    "scripted": "scripted",
    "random": "random",
    "noisy_expert": "near_success",
    "truncated_expert": "near_success",
    "undo_expert": "near_success",
    "wrong_direction": "near_success",
    "short_push": "near_success",
    "high_push": "near_success",
    PLANNER: "random",
}


def kinds_for(task: TaskSpec) -> tuple[str, ...]:
    """The attempt kinds of ``task``, cycled by attempt index (``--kinds`` overrides them)."""
    if _KINDS[0]:
        return _KINDS[0]
    return CUP_PUSH_KINDS if isinstance(task.expert, CupPushExpert) else KINDS


def _with_expert(
    env: MetaWorldTaskEnv, expert: CupPushExpert, seed: int, ids: Sequence[int]
) -> Any:
    """Run ``expert`` in place of the task's own (noise 0.03), then restore the task."""
    task = env.task
    env.task = replace(task, expert=expert)
    try:
        return env.run_expert(seed, render=ids, noise=0.03)
    finally:
        env.task = task


@dataclass
class Attempt:
    index: int
    kind: str
    seed: int
    success: bool
    frames: np.ndarray
    values: dict[str, Any]
    extra: dict[str, Any]


_ENV: MetaWorldTaskEnv | None = None
_SCENE: FixedScene | None = None
"""The worker's scene: None for the named variant, a ``FixedScene`` for a custom one (the
sweep's cells), or ``RANDOMIZED`` for a new random scene per attempt."""
RANDOMIZED = "randomized"


_ENV_TASK: list[Any] = [None]
"""The worker's task as named (randomised scenes re-orient it per attempt)."""
_KINDS: list[tuple[str, ...]] = [()]
"""The worker's attempt kinds when ``--kinds`` names them (empty: the task's own)."""


@dataclass(frozen=True)
class FixedScene:
    """A custom scene for every attempt: a variant (camera, colours, arrangement), lighting."""

    variant: SceneVariant | None
    lighting: Lighting | None = None
    margin: CameraMargin | None = None
    """Randomised scenes only (``variant`` None): how far beyond the sweep's range the cameras
    are drawn."""


def _init(
    task: str,
    variant: str,
    scene_seed: int,
    scene: FixedScene | None = None,
    kinds: tuple[str, ...] = (),
) -> None:
    global _ENV, _SCENE
    _KINDS[0] = kinds
    base = variant if variant in VARIANTS else "train"
    _ENV = MetaWorldTaskEnv(task, base, scene_seed=scene_seed)
    _SCENE = scene
    if scene is not None and scene.variant is not None:
        _ENV.set_scene(scene.variant, scene.lighting)
        _ENV.set_task(oriented_task(get_task(task), scene.variant.camera))
    _ENV_TASK[0] = get_task(task)


def _prepare(env: MetaWorldTaskEnv, seed: int) -> dict[str, Any]:
    """Set the attempt's scene (randomised scenes only); returns what to record of it."""
    if _SCENE is None or _SCENE.variant is not None:
        return {}
    sc = random_scene(seed, _SCENE.margin)
    env.set_scene(sc.variant, sc.lighting)
    env.set_task(oriented_task(_ENV_TASK[0], sc.variant.camera))
    return {"scene": sc.describe()}


def _expert_actions(
    env: MetaWorldTaskEnv, seed: int, noise: float, rng: np.random.Generator, frames: int
) -> list[np.ndarray]:
    env.reset(seed)
    out = []
    for _ in range(frames):
        a = env.expert_action() + rng.uniform(-noise, noise, 4).astype(np.float32)
        a = np.clip(a, -1, 1)
        out.append(a)
        env.step(a)
    return out


def parse_kinds(text: str) -> tuple[str, ...]:
    """``--kinds`` ("planner" or "random,planner"): attempt kinds, each one of ``SOURCE``'s."""
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    unknown = [k for k in kinds if k not in SOURCE]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(f"unknown kinds {unknown}; known: {sorted(SOURCE)}")
    return kinds


def parse_offsets(text: str) -> list[int]:
    """``--segment-frames`` ("3,8,15"): env frames within each segment, 1-based."""
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--segment-frames: {e}") from e
    if not out or any(v < 1 for v in out) or out != sorted(set(out)):
        raise argparse.ArgumentTypeError("--segment-frames needs increasing integers >= 1")
    return out


def stored_frames_at(n: int, t: int, offsets: Sequence[int]) -> list[int]:
    """Env frames stored when each of ``t`` equal segments keeps the frames ``offsets`` (1-based
    within the segment): ``n = 60, t = 4, offsets = 3,8,15`` stores actions 3, 8, 15, 18, 23,
    30, ... 60, whose segment middles (8, 23, 38, 53) and segment ends (15, 30, 45, 60) are
    exactly the frames a 60-frame rollout gives under either sampling rule."""
    if n % t:
        raise ValueError(f"{n} frames do not split into {t} equal segments")
    seg = n // t
    if max(offsets) > seg:
        raise ValueError(f"segment frame {max(offsets)} exceeds the segment length {seg}")
    return [k * seg + o for k in range(t) for o in offsets]


def stored_frames(n: int, t: int, per_segment: int) -> list[int]:
    """Env frame indices (1: after the first action) stored of an ``n``-action episode: all of
    them when ``per_segment`` is 0, else the segment middles of ``per_segment`` sub-segments in
    each of ``t`` equal segments (``n = 60, t = 4, per_segment = 3``: actions 3, 8, 13, 18, ...).
    """
    if per_segment <= 0:
        return list(range(1, n + 1))
    if n % t:
        raise ValueError(f"{n} frames do not split into {t} equal segments")
    seg = n // t
    if per_segment > seg:
        raise ValueError(f"{per_segment} frames per segment exceed the segment length {seg}")
    offsets = [((2 * j + 1) * seg) // (2 * per_segment) for j in range(per_segment)]
    return [k * seg + o + 1 for k in range(t) for o in offsets]


def attempt(index: int, base_seed: int, render: tuple[int, ...] | None = None) -> Attempt:
    """One episode of the kind chosen by `index` (deterministic in (base_seed, index)), with
    the env frames `render` drawn (every frame when None; nothing when empty)."""
    env = _ENV
    if env is None:
        raise RuntimeError("worker not initialised")
    seed = base_seed * 1_000_003 + index
    scene = _prepare(env, seed)
    kinds = kinds_for(env.task)
    kind = kinds[index % len(kinds)]
    rng = np.random.default_rng(seed)
    n = env.frames_per_episode
    ids: Sequence[int] = range(1, n + 1) if render is None else render
    if kind == "scripted":
        ep = env.run_expert(seed, render=ids, noise=0.03)
    elif kind == "noisy_expert":
        ep = env.run_expert(seed, render=ids, noise=float(rng.uniform(0.3, 0.8)))
    elif kind == PLANNER:
        env.reset(seed)
        ep = env.run(rng.uniform(-1.0, 1.0, (n, 4)).astype(np.float32), render=ids)
    elif kind == "random":
        env.reset(seed)
        # Smoothed random exploration: a random walk in action space.
        steps = rng.uniform(-0.4, 0.4, (n, 4))
        actions = np.clip(np.cumsum(steps, axis=0), -1, 1).astype(np.float32)
        ep = env.run(actions, render=ids)
    elif kind in ("wrong_direction", "short_push", "high_push"):
        ex = env.task.expert
        assert isinstance(ex, CupPushExpert)
        if kind == "wrong_direction":
            turn = math.radians(float(rng.choice([-1.0, 1.0]) * rng.uniform(90.0, 180.0)))
            c, s_ = math.cos(turn), math.sin(turn)
            d = (
                c * ex.direction[0] - s_ * ex.direction[1],
                s_ * ex.direction[0] + c * ex.direction[1],
            )
            ex = replace(ex, direction=d)
        elif kind == "short_push":
            ex = replace(ex, distance=float(rng.uniform(0.1, 0.45)) * ex.distance)
        else:
            ex = replace(ex, push_height=float(rng.uniform(0.06, 0.09)))
        ep = _with_expert(env, ex, seed, ids)
    elif kind == "truncated_expert":
        k = int(rng.integers(n // 10, n // 3))
        actions = _expert_actions(env, seed, 0.03, rng, k)
        env.reset(seed)
        plan = np.zeros((n, 4), np.float32)
        plan[:k] = np.stack(actions)
        ep = env.run(plan, render=ids)
    else:  # undo_expert: get there, then play the movements back in reverse
        k = int(rng.integers(n // 3, (2 * n) // 3))
        actions = np.stack(_expert_actions(env, seed, 0.03, rng, k))
        back = -actions[::-1].copy()
        back[:, 3] = actions[::-1, 3]
        plan = np.zeros((n, 4), np.float32)
        plan[:k] = actions
        m = min(n - k, k)
        plan[k : k + m] = back[:m]
        env.reset(seed)
        ep = env.run(plan, render=ids)
    if ep.frames is None and len(ids) > 0:
        raise RuntimeError("no frames rendered")
    values = {
        k: (bool(v) if isinstance(v, bool | np.bool_) else float(v))
        for k, v in ep.result.values.items()
    }
    frames = ep.frames if ep.frames is not None else np.zeros((0, 0, 0, 3), np.uint8)
    if ep.success_at:
        scene["success_at_stored_frames"] = [bool(v) for v in ep.success_at]
    return Attempt(index, kind, seed, bool(ep.success), frames, values, scene)


def _attempt_star(args: tuple[int, int, tuple[int, ...]]) -> Attempt:
    return attempt(*args)


def _outcome_star(args: tuple[int, int]) -> tuple[int, bool]:
    """(index, success) of an attempt played without rendering."""
    a = attempt(args[0], args[1], ())
    return a.index, a.success


def write_attempt(
    writer: EpisodeWriter,
    episode_id: str,
    a: Attempt,
    spec: TaskSpec,
    variant: str,
    ids: Sequence[int],
    **metadata: Any,
) -> None:
    """Writes attempt ``a`` as episode ``episode_id``, with its generator, the criterion's
    values, the stored env frames and ``metadata``."""
    collection.write_attempt(
        writer,
        episode_id,
        a,
        instruction=spec.instruction,
        source=SOURCE[a.kind],
        variant=variant,
        metadata={**metadata, "task_key": spec.key, "frames_after_action": list(ids), **a.extra},
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", required=True, help="task key or instruction")
    ap.add_argument("--variant", default="train")
    ap.add_argument("--successes", type=int, default=280)
    ap.add_argument("--failures", type=int, default=280)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=max(1, (mp.cpu_count() or 2)))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene-seed", type=int, default=0)
    ap.add_argument("--max-attempts", type=int, default=0, help="0: 50 x the episodes asked for")
    ap.add_argument(
        "--frames-per-segment",
        type=int,
        default=0,
        help="store only this many frames in each of --segments segments (0: all 60)",
    )
    ap.add_argument("--segments", type=int, default=4, help="the model's frames per video (T)")
    ap.add_argument(
        "--segment-frames",
        type=parse_offsets,
        default=None,
        help="store these env frames (1-based) of each segment, e.g. 3,8,15 (overrides "
        "--frames-per-segment)",
    )
    ap.add_argument(
        "--randomize",
        action="store_true",
        help="a random scene per attempt (appearance.random_scene: camera outside the held-out "
        "band, colours, lighting, object shift); cup directions follow the camera",
    )
    ap.add_argument(
        "--kinds",
        type=parse_kinds,
        default=(),
        help=f"attempt kinds to cycle through, comma-separated (default: the task's own); "
        f"{PLANNER!r} is what a visual-MPC plan proposes",
    )
    ap.add_argument(
        "--camera-margin",
        type=CameraMargin.parse,
        default=None,
        help="with --randomize: widen the cameras' range beyond the sweep's by AZ,EL,DIST "
        "(degrees, degrees, metres on each side), e.g. 20,10,0.1",
    )
    args = ap.parse_args(argv)
    if args.camera_margin is not None and not args.randomize:
        ap.error("--camera-margin needs --randomize")
    scene = FixedScene(None, margin=args.camera_margin) if args.randomize else None
    if args.randomize and args.variant == "train":
        args.variant = RANDOMIZED
    return run(args, scene)


def run(args: argparse.Namespace, scene: FixedScene | None) -> int:
    """Collect as ``main`` does, with ``scene`` (None: the named variant) for every attempt."""

    spec = get_task(args.task)
    writer = open_writer(args.out)
    prefix = f"{spec.key}-{args.variant}-s{args.seed}"
    have, start = resume(writer, prefix)
    want = {True: args.successes, False: args.failures}
    limit = args.max_attempts or 50 * (args.successes + args.failures)
    print(
        f"{spec.instruction} [{args.variant}]: have {have[True]} successes, {have[False]} "
        f"failures; resuming at attempt {start}",
        file=sys.stderr,
        flush=True,
    )
    ctx = mp.get_context("spawn")
    with ctx.Pool(
        args.workers,
        initializer=_init,
        initargs=(spec.key, args.variant, args.scene_seed, scene, args.kinds),
    ) as pool:
        if args.segment_frames:
            ids = tuple(stored_frames_at(60, args.segments, args.segment_frames))
        else:
            ids = tuple(stored_frames(60, args.segments, args.frames_per_segment))

        def record(a: Attempt) -> None:
            write_attempt(
                writer,
                f"{prefix}-{a.index:06d}",
                a,
                spec,
                args.variant,
                ids,
                scene_seed=args.scene_seed,
            )
            done = have[True] + (a.success is True), have[False] + (a.success is False)
            print(
                f"[{done[0]}/{want[True]} successes, {done[1]}/{want[False]} "
                f"failures] attempt {a.index} {a.kind}: "
                f"{'success' if a.success else 'failure'}",
                file=sys.stderr,
                flush=True,
            )

        collect_balanced(
            have,
            want,
            start,
            limit,
            lambda batch: pool.imap(_outcome_star, ((i, args.seed) for i in batch), chunksize=4),
            lambda keep: pool.imap(_attempt_star, ((i, args.seed, ids) for i in keep)),
            record,
        )
        pool.terminate()
    writer.close()
    short = {k: want[k] - have[k] for k in (True, False) if have[k] < want[k]}
    if short:
        print(f"stopped after {limit} attempts short of {short}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
