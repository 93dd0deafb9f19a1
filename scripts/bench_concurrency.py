"""Concurrency against one big request, through a running server: C clients, each in its own
thread and channel, each sending 1-trajectory requests back to back, against one request of
the same total number of rollouts. Prints throughput (frames/s), p50/p99 latency, the ratio to
the big request, and the server's RSS if its pid is given.

Usage: python scripts/bench_concurrency.py --addr 127.0.0.1:50051 [--clients 16]
       [--requests-per-client 20] [--server-pid PID] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.loadtest import rss_mib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--requests-per-client", type=int, default=20)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--width", type=int, default=180)
    ap.add_argument("--instruction", default="closing drawer")
    ap.add_argument("--server-pid", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    total = args.clients * args.requests_per_client
    videos = [
        rng.integers(0, 256, (args.frames, args.height, args.width, 3), dtype=np.uint8)
        for _ in range(total)
    ]
    with RewardClient(args.addr, timeout=3600) as c:
        c.wait_for_health(timeout=120)
        info = c.info()
        c.score(args.instruction, videos[:2])  # warm
        t0 = time.perf_counter()
        c.score(args.instruction, videos)
        big = time.perf_counter() - t0
    frames_scored = total * info.frames_per_trajectory
    latencies: list[float] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        with RewardClient(args.addr, timeout=3600) as c:
            c.info()
            mine = []
            for r in range(args.requests_per_client):
                v = videos[k * args.requests_per_client + r]
                t = time.perf_counter()
                c.score(args.instruction, [v])
                mine.append(time.perf_counter() - t)
            with lock:
                latencies.extend(mine)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    conc = time.perf_counter() - t0
    lat = sorted(latencies)
    result = {
        "model_id": info.model_id,
        "precision": info.precision,
        "rollouts": total,
        "big_request_s": round(big, 3),
        "big_request_frames_per_s": round(frames_scored / big, 1),
        "clients": args.clients,
        "concurrent_s": round(conc, 3),
        "concurrent_frames_per_s": round(frames_scored / conc, 1),
        "ratio_to_big_request": round(big / conc, 3),
        "latency_p50_ms": round(1e3 * statistics.median(lat), 1),
        "latency_p99_ms": round(1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))], 1),
        "server_mib": rss_mib(args.server_pid),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
