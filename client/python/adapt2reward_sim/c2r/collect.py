"""``python -m adapt2reward_sim.c2r.collect``: Concept2Robot-style robot episodes for training
and evaluation, in the dataset format of docs/datasets.md.

Each episode stores 12 of its 49 frames: three in each of the model's four segments, centred
on the segment middles, so that training with segment-middle sampling (and no temporal jitter)
sees exactly the four frames the server picks from a full 49-frame video (steps 7, 19, 31, 43).

Successes come from the scripted expert with small uniform noise on its action (the paper's
"hard-coded script with uniform noise") and from random actions that happen to pass; failures
from random exploration and from near-successes (a very noisy expert, the expert's motion cut
short, pointed the wrong way, or with the wrong gripper command). Every label is the task's
criterion, never the generator. Attempt ``i`` is seeded from (seed, i), so a rerun into the same
directory resumes; attempts are played without rendering first, and only the kept ones are
replayed with their frames drawn (checked to give the same outcome). One env per worker.

Example (from ``client/python``)::

    python -m adapt2reward_sim.c2r.collect --out data/c2r/train --tasks train \\
        --successes 50 --failures 50 --variant train
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..collection import collect_balanced, open_writer, resume, write_attempt
from .env import FRAMES, C2REnv
from .tasks import HELDOUT_TASKS, TASKS, TRAIN_TASKS, get_task
from .variants import VARIANTS

KINDS = ("scripted", "random", "noisy_expert", "short_expert", "wrong_direction", "wrong_grip")
SOURCE = {
    "scripted": "scripted",
    "random": "random",
    "noisy_expert": "near_success",
    "short_expert": "near_success",
    "wrong_direction": "near_success",
    "wrong_grip": "near_success",
}
STORED_STEPS = (4, 7, 10, 16, 19, 22, 28, 31, 34, 40, 43, 46)
"""Trajectory steps (1-based) whose frames are stored: the server's segment middles of a
49-frame video at T = 4 are steps 7, 19, 31, 43, the middles of these 12."""


@dataclass
class Attempt:
    index: int
    kind: str
    seed: int
    success: bool
    frames: np.ndarray | None
    values: dict[str, float]
    action: list[float]


_ENV: C2REnv | None = None


def _init(task: str, variant: str) -> None:
    global _ENV
    _ENV = C2REnv(task, variant)


def attempt_action(env: C2REnv, kind: str, rng: np.random.Generator) -> np.ndarray:
    """The goal action of an attempt of ``kind`` (``env`` already reset)."""
    a = env.expert_action()
    if kind == "scripted":
        return np.clip(a + rng.uniform(-0.1, 0.1, 7), -1, 1)
    if kind == "random":
        return rng.uniform(-1, 1, 7)
    if kind == "noisy_expert":
        return np.clip(a + rng.uniform(-1, 1, 7) * rng.uniform(0.3, 0.8), -1, 1)
    if kind == "short_expert":
        b = a.copy()
        b[3:6] *= rng.uniform(0.1, 0.5)
        return b
    if kind == "wrong_direction":
        b = a.copy()
        turn = math.radians(float(rng.choice([-1.0, 1.0]) * rng.uniform(60.0, 180.0)))
        c, s = math.cos(turn), math.sin(turn)
        b[3], b[4] = c * a[3] - s * a[4], s * a[3] + c * a[4]
        b[0], b[1] = -a[0], -a[1]
        return np.clip(b, -1, 1)
    b = a.copy()  # wrong_grip: another gripper command
    b[6] = float(rng.choice([g for g in (-1.0, 0.0, 1.0) if abs(g - a[6]) > 0.5]))
    return b


def attempt(index: int, base_seed: int, render: Sequence[int]) -> Attempt:
    env = _ENV
    if env is None:
        raise RuntimeError("worker not initialised")
    seed = base_seed * 1_000_003 + index
    kind = KINDS[index % len(KINDS)]
    rng = np.random.default_rng([seed, 11])
    env.reset(seed)
    action = attempt_action(env, kind, rng)
    ep = env.run(action, render)
    values = {k: float(v) for k, v in ep.outcome.values.items()}
    return Attempt(index, kind, seed, ep.success, ep.frames, values, action.tolist())


def _outcome_star(args: tuple[int, int]) -> tuple[int, bool]:
    a = attempt(args[0], args[1], ())
    return a.index, a.success


def _attempt_star(args: tuple[int, int]) -> Attempt:
    return attempt(args[0], args[1], STORED_STEPS)


def collect_task(
    task: str,
    variant: str,
    out: Path,
    successes: int,
    failures: int,
    seed: int,
    pool: mp.pool.Pool,
    max_attempts: int = 0,
) -> bool:
    """Collects one task's episodes into ``out`` (resuming); False when short after the
    attempt limit (50x the episodes asked for unless given)."""
    spec = get_task(task)
    writer = open_writer(out)
    prefix = f"c2r-{spec.key}-{variant}-s{seed}"
    have, start = resume(writer, prefix)
    want = {True: successes, False: failures}
    limit = max_attempts or 50 * (successes + failures)

    def record(a: Attempt) -> None:
        write_attempt(
            writer,
            f"{prefix}-{a.index:06d}",
            a,
            instruction=spec.instruction,
            source=SOURCE[a.kind],
            variant=variant,
            metadata={
                "task_key": spec.key,
                "domain": "c2r",
                "split": spec.split,
                "action": a.action,
                "frames_after_step": list(STORED_STEPS),
                "episode_frames": FRAMES,
            },
        )

    def progress(nxt: int) -> None:
        print(
            f"{spec.key} [{variant}]: {have[True]}/{want[True]} successes, "
            f"{have[False]}/{want[False]} failures after {nxt} attempts",
            file=sys.stderr,
            flush=True,
        )

    collect_balanced(
        have,
        want,
        start,
        limit,
        lambda batch: pool.imap(_outcome_star, ((i, seed) for i in batch), chunksize=4),
        lambda keep: pool.imap(_attempt_star, ((i, seed) for i in keep)),
        record,
        progress,
    )
    writer.close()
    return have[True] >= want[True] and have[False] >= want[False]


def task_names(names: Sequence[str]) -> list[str]:
    """Task keys from names, with ``train``, ``heldout`` and ``all`` for the splits."""
    out: list[str] = []
    for n in names:
        if n == "train":
            out += TRAIN_TASKS
        elif n == "heldout":
            out += HELDOUT_TASKS
        elif n == "all":
            out += list(TASKS)
        else:
            out.append(get_task(n).key)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["train"], help="keys, or train/heldout/all")
    ap.add_argument("--variants", nargs="+", default=["train"], choices=VARIANTS)
    ap.add_argument("--successes", type=int, default=50)
    ap.add_argument("--failures", type=int, default=50)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=max(1, mp.cpu_count() or 2))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-attempts", type=int, default=0)
    args = ap.parse_args(argv)
    ok = True
    ctx = mp.get_context("spawn")
    for variant in args.variants:
        for task in task_names(args.tasks):
            with ctx.Pool(args.workers, initializer=_init, initargs=(task, variant)) as pool:
                ok &= collect_task(
                    task,
                    variant,
                    args.out,
                    args.successes,
                    args.failures,
                    args.seed,
                    pool,
                    args.max_attempts,
                )
                pool.terminate()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
