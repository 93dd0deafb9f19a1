"""``python -m adapt2reward_sim.metaworld.collect``: robot episodes for training, in the
dataset format of docs/datasets.md (60 frames each: the images after each of the 60 actions).

Successes come from the scripted expert with uniform action noise in [-0.03, 0.03] and from
random action sequences; failures from random exploration and from near-successes (a very noisy
expert, a truncated expert, an expert that gets there and undoes it). Every episode's label is
the ground-truth criterion, never how it was generated. Episodes are kept until the requested
numbers of successes and failures are reached (balanced); attempt i is seeded from (seed, i),
so a rerun into the same directory resumes where it stopped. One environment per worker process.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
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


def attempt(index: int, base_seed: int) -> Attempt:
    """One episode of the kind chosen by `index` (deterministic in (base_seed, index))."""
    env = _ENV
    if env is None:
        raise RuntimeError("worker not initialised")
    kind = KINDS[index % len(KINDS)]
    seed = base_seed * 1_000_003 + index
    rng = np.random.default_rng(seed)
    n = env.frames_per_episode
    if kind == "scripted":
        ep = env.run_expert(seed, render=range(1, n + 1), noise=0.03)
    elif kind == "noisy_expert":
        ep = env.run_expert(seed, render=range(1, n + 1), noise=float(rng.uniform(0.3, 0.8)))
    elif kind == "random":
        env.reset(seed)
        # Smoothed random exploration: a random walk in action space.
        steps = rng.uniform(-0.4, 0.4, (n, 4))
        actions = np.clip(np.cumsum(steps, axis=0), -1, 1).astype(np.float32)
        ep = env.run(actions, render=range(1, n + 1))
    elif kind == "truncated_expert":
        k = int(rng.integers(n // 10, n // 3))
        actions = _expert_actions(env, seed, 0.03, rng, k)
        env.reset(seed)
        plan = np.zeros((n, 4), np.float32)
        plan[:k] = np.stack(actions)
        ep = env.run(plan, render=range(1, n + 1))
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
        ep = env.run(plan, render=range(1, n + 1))
    if ep.frames is None:
        raise RuntimeError("no frames rendered")
    values = {
        k: (bool(v) if isinstance(v, bool | np.bool_) else float(v))
        for k, v in ep.result.values.items()
    }
    return Attempt(index, kind, seed, bool(ep.success), ep.frames, values)


def _attempt_star(args: tuple[int, int]) -> Attempt:
    return attempt(*args)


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
        jobs = ((i, args.seed) for i in range(start, limit))
        for a in pool.imap(_attempt_star, jobs, chunksize=1):
            if have[a.success] >= want[a.success]:
                if have[True] >= want[True] and have[False] >= want[False]:
                    break
                continue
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
                },
            )
            have[a.success] += 1
            print(
                f"[{have[True]}/{want[True]} successes, {have[False]}/{want[False]} failures] "
                f"attempt {a.index} {a.kind}: {'success' if a.success else 'failure'}",
                file=sys.stderr,
                flush=True,
            )
            if have[True] >= want[True] and have[False] >= want[False]:
                break
        pool.terminate()
    writer.close()
    short = {k: want[k] - have[k] for k in (True, False) if have[k] < want[k]}
    if short:
        print(f"stopped after {limit} attempts short of {short}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
