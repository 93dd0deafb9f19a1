"""``python -m adapt2reward_sim.c2r.bench``: how fast the Concept2Robot-style episodes run.

1. One episode (reset + 49 trajectory steps + settling) simulated without rendering, with the
   4 frames a T = 4 model samples rendered, and with all 49 frames rendered (median of N).
2. With ``--server``: the RL loop's throughput, episodes per second, with the server's reward
   in it (batches of 16 episodes over the worker processes, one ``ScoreTrajectories`` per
   batch), and the share of a batch spent waiting for the server.

Writes a JSON report with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient

from .env import FRAMES, C2REnv
from .rl import EnvPool, RLConfig, model_frame_steps, server_rewards
from .tasks import get_task


def episode_times(task: str, n: int) -> dict[str, float]:
    env = C2REnv(task)
    rng = np.random.default_rng(0)
    out = {}
    for name, steps in (
        ("no_render", ()),
        ("render_4", (7, 19, 31, 43)),
        ("render_49", tuple(range(1, FRAMES + 1))),
    ):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            env.reset(i)
            env.run(rng.uniform(-1, 1, 7), steps)
            times.append(time.perf_counter() - t0)
        out[f"episode_{name}_ms"] = 1000 * statistics.median(times)
    env.close()
    return out


def rl_throughput(task: str, address: str, batches: int, workers: int) -> dict[str, float]:
    client = RewardClient(address)
    model_id, steps = model_frame_steps(client)
    score = server_rewards(client, "success_probability")
    pool = EnvPool(task, "train", workers)
    cfg = RLConfig()
    instruction = get_task(task).instruction
    rng = np.random.default_rng(0)
    sim = srv = 0.0
    t0 = time.perf_counter()
    try:
        pool.observe(list(range(cfg.batch)))  # start the workers
        t0 = time.perf_counter()
        for b in range(batches):
            seeds = [b * cfg.batch + i for i in range(cfg.batch)]
            t1 = time.perf_counter()
            pool.observe(seeds)
            results = pool.rollout(seeds, rng.uniform(-1, 1, (cfg.batch, 7)), steps)
            t2 = time.perf_counter()
            score(instruction, results)
            srv += time.perf_counter() - t2
            sim += t2 - t1
    finally:
        pool.close()
        client.close()
    total = time.perf_counter() - t0
    return {
        "model_id": model_id,  # type: ignore[dict-item]
        "rl_episodes_per_s": batches * cfg.batch / total,
        "rl_server_share": srv / total,
        "rl_simulation_share": sim / total,
        "workers": workers,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="push_box_left_to_right")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--server", default=None)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    report: dict[str, object] = {"task": args.task}
    report.update(episode_times(args.task, args.episodes))
    if args.server:
        report.update(rl_throughput(args.task, args.server, args.batches, args.workers))
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
