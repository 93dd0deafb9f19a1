"""Memory bound under a fast load: P processes, each with its own channel, send max-size requests
at once (raw frames, every frame sent: no client-side sampling) to a running server, R rounds.
Every call must end scored or RESOURCE_EXHAUSTED (none lost); prints the counts, the server's
RSS before and its peak (VmHWM) after, and the server's memory-budget metrics.

Usage: python scripts/bench_memory.py --addr 127.0.0.1:50051 --server-pid PID
       [--processes 24] [--rounds 2] [--mib 230] [--metrics 127.0.0.1:9464] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
import urllib.request
from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient, RewardServiceError
from adapt2reward_client.loadtest import rss_mib


def metric(addr: str, name: str) -> float | None:
    """One sample of the server's /metrics."""
    text = urllib.request.urlopen(f"http://{addr}/metrics", timeout=10).read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return None


def worker(args: tuple[str, int, int, int, mp.synchronize.Barrier]) -> list[str]:
    """Sends `rounds` requests of about `mib` MiB, all processes together; returns the codes."""
    addr, mib, rounds, seed, barrier = args
    frames, h, w = 60, 120, 180
    n = max(1, mib * 2**20 // (frames * h * w * 3))
    rng = np.random.default_rng(seed)
    videos = [rng.integers(0, 256, (frames, h, w, 3), dtype=np.uint8) for _ in range(n)]
    codes = []
    with RewardClient(addr, timeout=600) as c:
        c.wait_for_health(timeout=120)
        for _ in range(rounds):
            barrier.wait(timeout=600)
            try:
                c.score("closing drawer", videos, sample=False)
                codes.append("OK")
            except RewardServiceError as e:
                codes.append(e.code)
            except Exception as e:  # counted as lost, and named
                codes.append(f"{type(e).__name__}: {e}"[:200])
    return codes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--server-pid", type=int, required=True)
    ap.add_argument("--processes", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--mib", type=int, default=230, help="request size (MiB)")
    ap.add_argument("--metrics", default=None, help="the server's metrics address")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    before = rss_mib(args.server_pid)
    ctx = mp.get_context("spawn")
    barrier = ctx.Manager().Barrier(args.processes)
    t0 = time.perf_counter()
    jobs = [(args.addr, args.mib, args.rounds, i, barrier) for i in range(args.processes)]
    with ctx.Pool(args.processes) as pool:
        codes = [c for per in pool.map(worker, jobs) for c in per]
    seconds = time.perf_counter() - t0
    counts = {code: codes.count(code) for code in sorted(set(codes))}
    lost = len(codes) - counts.get("OK", 0) - counts.get("RESOURCE_EXHAUSTED", 0)
    result = {
        "processes": args.processes,
        "rounds": args.rounds,
        "request_mib": args.mib,
        "calls": len(codes),
        "codes": counts,
        "lost_or_other": lost,
        "seconds": round(seconds, 1),
        "rss_before_mib": before,
        "rss_after_mib": rss_mib(args.server_pid),
    }
    if args.metrics:
        for name in ("a2r_memory_budget_bytes", "a2r_memory_in_use_peak_bytes"):
            value = metric(args.metrics, name)
            result[name.removeprefix("a2r_").replace("_bytes", "_mib")] = (
                None if value is None else round(value / 2**20, 1)
            )
    print(json.dumps(result, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
