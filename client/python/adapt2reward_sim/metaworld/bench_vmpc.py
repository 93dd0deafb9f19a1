"""``python -m adapt2reward_sim.metaworld.bench_vmpc``: seconds per visual-MPC step (one plan:
G candidates rolled out from the saved state, their frames rendered and scored, the best
executed), split into simulation, rendering and scoring (with ``--workers N`` the candidates are
rolled out in N processes, and simulation and rendering are summed over them). The candidates
are rolled out in MuJoCo's C rollout (``metaworld.batch_rollout``) unless ``--rollout
serial``; ``--rollout batch serial`` alternates the two in one run. Prints one JSON
line per repeat and rollout mode."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

from adapt2reward_client import RewardClient

from ..vmpc import (
    PlanConfig,
    RolloutPool,
    StreamingServerReward,
    oracle_reward,
    plan_and_execute,
)
from .env import MetaWorldTaskEnv
from .tasks import get_task


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--addr", default=None, help="reward server (default: oracle scoring)")
    ap.add_argument("--task", default="close_drawer")
    ap.add_argument("--variant", default="train")
    ap.add_argument("--candidates", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument(
        "--stream-chunk",
        type=int,
        default=0,
        help="send candidates over StreamScores in chunks of this many as they are rendered",
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=1,
        help="roll the candidates out in this many worker processes (1: in this one)",
    )
    ap.add_argument(
        "--rollout",
        choices=("batch", "serial"),
        nargs="+",
        default=["batch"],
        help="candidates rolled out in MuJoCo's C rollout (batch) or one env.step at a time "
        "(serial); several: alternated, one line each per repeat",
    )
    ap.add_argument(
        "--rollout-threads",
        type=int,
        default=1,
        help="threads of the C rollout in this process (with --workers, each worker has 1)",
    )
    args = ap.parse_args(argv)
    spec = get_task(args.task)
    envs, pools = {}, {}
    for mode in args.rollout:
        batch = mode == "batch"
        envs[mode] = MetaWorldTaskEnv(
            spec.key, args.variant, rollout_threads=args.rollout_threads, batch_rollout=batch
        )
        if args.workers > 1:
            make_env = functools.partial(
                MetaWorldTaskEnv, spec.key, args.variant, batch_rollout=batch
            )
            pools[mode] = RolloutPool(make_env, args.workers)
    client = None
    model_id = "oracle"
    frames_per_video, sampling = 4, 1
    if args.addr:
        client = RewardClient(args.addr, timeout=3600)
        client.wait_for_health(timeout=120)
        info = client.info()
        model_id, frames_per_video = info.model_id, info.frames_per_trajectory
        sampling = int(info.sampling)
        reward = StreamingServerReward(client)
    else:
        reward = oracle_reward()
    for r, mode in ((r, mode) for r in range(args.repeats) for mode in args.rollout):
        env, pool = envs[mode], pools.get(mode)
        env.reset(r)
        cfg = PlanConfig(
            candidates=args.candidates,
            frames_per_video=frames_per_video,
            sampling=sampling,
            seed=r,
            stream_chunk=args.stream_chunk,
        )
        t0 = time.perf_counter()
        res = plan_and_execute(env, spec.instruction, reward, cfg, pool)
        total = time.perf_counter() - t0
        t = res.timing
        print(
            json.dumps(
                {
                    "task": spec.key,
                    "candidates": args.candidates,
                    "stream_chunk": args.stream_chunk,
                    "workers": args.workers,
                    "rollout": mode,
                    "rollout_threads": args.rollout_threads,
                    "model_id": model_id,
                    "seconds": round(total, 2),
                    "simulation_s": round(t.simulation, 2),
                    "rendering_s": round(t.rendering, 2),
                    "scoring_s": round(t.scoring, 2),
                    "success": res.success,
                }
            ),
            flush=True,
        )
    for pool in pools.values():
        pool.close()
    if client is not None:
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
