"""Time scoring N rollouts of T frames (raw RGB8) through a running server from Python.

Usage: python scripts/bench_server.py --addr 127.0.0.1:50051 [--rollouts 300] [--frames 4]
Prints one line per repeat and the median, as JSON lines.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from adapt2reward_client import RewardClient


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--rollouts", type=int, default=300)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--width", type=int, default=180)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--instruction", default="closing drawer")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    videos = [
        rng.integers(0, 256, (args.frames, args.height, args.width, 3), dtype=np.uint8)
        for _ in range(args.rollouts)
    ]
    times = []
    with RewardClient(args.addr, timeout=3600) as client:
        client.wait_for_health(timeout=120)
        model = client.info().model_id
        for r in range(args.repeats):
            t0 = time.perf_counter()
            result = client.score_with_metadata(args.instruction, videos)
            dt = time.perf_counter() - t0
            times.append(dt)
            print(
                json.dumps(
                    {
                        "repeat": r,
                        "model_id": model,
                        "rollouts": args.rollouts,
                        "frames": args.frames,
                        "seconds": round(dt, 3),
                        "rollouts_per_s": round(args.rollouts / dt, 2),
                        "server_compute_s": round(result.compute_time_us / 1e6, 3),
                        "requests": result.num_requests,
                    }
                )
            )
    print(json.dumps({"median_seconds": round(statistics.median(times), 3)}))


if __name__ == "__main__":
    main()
