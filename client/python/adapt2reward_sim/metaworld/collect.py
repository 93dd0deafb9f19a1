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
import multiprocessing as mp
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adapt2reward_client.episodes import EpisodeWriter

from .env import MetaWorldTaskEnv
from .tasks import get_task

KINDS = ("scripted", "random", "noisy_expert", "truncated_expert", "undo_expert")
SOURCE = {
    "scripted": "scripted",
    "random": "random",
    "noisy_expert": "near_success",
    "truncated_expert": "near_success",
    "undo_expert": "near_success",
}


@dataclass
class Attempt:
    index: int
    kind: str
    seed: int
    success: bool
    frames: np.ndarray
    values: dict[str, Any]


_ENV: MetaWorldTaskEnv | None = None


def _init(task: str, variant: str, scene_seed: int) -> None:
    global _ENV
    _ENV = MetaWorldTaskEnv(task, variant, scene_seed=scene_seed)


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
    kind = KINDS[index % len(KINDS)]
    seed = base_seed * 1_000_003 + index
    rng = np.random.default_rng(seed)
    n = env.frames_per_episode
    ids: Sequence[int] = range(1, n + 1) if render is None else render
    if kind == "scripted":
        ep = env.run_expert(seed, render=ids, noise=0.03)
    elif kind == "noisy_expert":
        ep = env.run_expert(seed, render=ids, noise=float(rng.uniform(0.3, 0.8)))
    elif kind == "random":
        env.reset(seed)
        # Smoothed random exploration: a random walk in action space.
        steps = rng.uniform(-0.4, 0.4, (n, 4))
        actions = np.clip(np.cumsum(steps, axis=0), -1, 1).astype(np.float32)
        ep = env.run(actions, render=ids)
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
    return Attempt(index, kind, seed, bool(ep.success), frames, values)


def _attempt_star(args: tuple[int, int, tuple[int, ...]]) -> Attempt:
    return attempt(*args)


def _outcome_star(args: tuple[int, int]) -> tuple[int, bool]:
    """(index, success) of an attempt played without rendering."""
    a = attempt(args[0], args[1], ())
    return a.index, a.success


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
    args = ap.parse_args(argv)

    spec = get_task(args.task)
    out: Path = args.out
    writer = (
        EpisodeWriter.append(out)
        if (out / "episodes.jsonl").is_file()
        else EpisodeWriter.create(out)
    )
    prefix = f"{spec.key}-{args.variant}-s{args.seed}"
    mine = [r for r in writer.records if r.id.startswith(prefix + "-")]
    have = {True: sum(r.success for r in mine), False: sum(not r.success for r in mine)}
    want = {True: args.successes, False: args.failures}
    start = 1 + max((int(r.metadata.get("attempt", -1)) for r in mine), default=-1)
    limit = args.max_attempts or 50 * (args.successes + args.failures)
    print(
        f"{spec.instruction} [{args.variant}]: have {have[True]} successes, {have[False]} "
        f"failures; resuming at attempt {start}",
        file=sys.stderr,
        flush=True,
    )
    ctx = mp.get_context("spawn")
    with ctx.Pool(
        args.workers, initializer=_init, initargs=(spec.key, args.variant, args.scene_seed)
    ) as pool:
        ids = tuple(stored_frames(60, args.segments, args.frames_per_segment))
        nxt = start
        while nxt < limit and (have[True] < want[True] or have[False] < want[False]):
            need = sum(max(0, want[k] - have[k]) for k in (True, False))
            batch = range(nxt, min(limit, nxt + max(16, min(256, 3 * need))))
            planned = dict(have)
            keep: dict[int, bool] = {}
            last = nxt - 1
            for i, ok in pool.imap(_outcome_star, ((i, args.seed) for i in batch), chunksize=4):
                last = i
                if planned[ok] < want[ok]:
                    keep[i] = ok
                    planned[ok] += 1
                if planned[True] >= want[True] and planned[False] >= want[False]:
                    break
            nxt = last + 1
            for a in pool.imap(_attempt_star, ((i, args.seed, ids) for i in keep)):
                if a.success != keep[a.index]:
                    raise RuntimeError(
                        f"attempt {a.index} replayed with rendering gave a different outcome"
                    )
                writer.write(
                    f"{prefix}-{a.index:06d}",
                    a.frames,
                    instruction=spec.instruction,
                    success=a.success,
                    source=SOURCE[a.kind],
                    variant=args.variant,
                    seed=a.seed,
                    metadata={
                        "attempt": a.index,
                        "generator": a.kind,
                        "criterion": a.values,
                        "scene_seed": args.scene_seed,
                        "task_key": spec.key,
                        "frames_after_action": list(ids),
                    },
                )
                have[a.success] += 1
                print(
                    f"[{have[True]}/{want[True]} successes, {have[False]}/{want[False]} "
                    f"failures] attempt {a.index} {a.kind}: "
                    f"{'success' if a.success else 'failure'}",
                    file=sys.stderr,
                    flush=True,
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
