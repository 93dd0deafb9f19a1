"""``python -m adapt2reward_client.loadtest``: a load and soak test of a running reward server
that checks every answer.

C clients, each on its own channel and thread, make N calls each: a mix of sizes (1 to 8
rollouts), instructions and kinds (unary ``ScoreTrajectories`` and ``StreamScores`` with
several batches). Every rollout's reward is compared with a reference score of that rollout
computed alone before the load starts, so a lost, reordered or wrong answer is counted, not
just an error. Latencies give p50/p99; the server's RSS is sampled over time (when its pid is
given). Writes ``loadtest.json`` and ``loadtest.png`` (latency and RSS over time) to ``--out``.

Rewards depend slightly on which calls share a frame-encoder batch when the server runs in
bf16 (about 1e-3), so the tolerance is a parameter (``--tolerance``; use 1e-5 with
``--precision f32`` servers).
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from adapt2reward_client.client import RewardClient, RewardServiceError

INSTRUCTIONS = ("closing drawer", "opening drawer", "moving the handle of the faucet")


@dataclass
class LoadResult:
    clients: int
    calls: int
    rollouts: int
    lost: int = 0
    wrong: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    latency_p50_ms: float = 0.0
    latency_p99_ms: float = 0.0
    rss_mib: list[tuple[float, float]] = field(default_factory=list)
    max_abs_error: float = 0.0


def rss_mib(pid: int | None) -> dict[str, float]:
    """VmRSS (now) and VmHWM (peak) of process `pid`, in MiB (empty when it is gone or None)."""
    out: dict[str, float] = {}
    if pid is None:
        return out
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = round(int(value.split()[0]) / 1024, 1)
    return out


def run_load(
    address: str,
    clients: int = 16,
    calls_per_client: int = 20,
    pool: int = 24,
    tolerance: float = 5e-3,
    server_pid: int | None = None,
    seed: int = 0,
) -> LoadResult:
    """Runs the load against ``address`` and returns what it counted (see the module header)."""
    rng = np.random.default_rng(seed)
    with RewardClient(address, timeout=600) as c:
        c.wait_for_health(timeout=120)
        info = c.info()
        h, w = info.image_height, info.image_width
        videos = [rng.integers(0, 256, (12, h, w, 3), dtype=np.uint8) for _ in range(pool)]
        # Reference: every (instruction, video) scored alone.
        reference = {
            (ins, i): c.score(ins, [v])[0].reward
            for ins in INSTRUCTIONS
            for i, v in enumerate(videos)
        }
    result = LoadResult(clients=clients, calls=clients * calls_per_client, rollouts=0)
    lock = threading.Lock()
    latencies: list[float] = []
    done = threading.Event()

    def check(ins: str, picks: list[int], rewards: list[float]) -> tuple[int, int, float]:
        lost = max(0, len(picks) - len(rewards))
        wrong, worst = 0, 0.0
        for i, r in zip(picks, rewards, strict=False):
            err = abs(r - reference[(ins, i)])
            worst = max(worst, err)
            wrong += err > tolerance
        return lost, wrong, worst

    def client(k: int) -> None:
        local = np.random.default_rng(seed * 1000 + k + 1)
        mine: list[float] = []
        counts = {"lost": 0, "wrong": 0, "rollouts": 0}
        worst = 0.0
        errors: dict[str, int] = {}
        with RewardClient(address, timeout=600) as c:
            for n in range(calls_per_client):
                ins = INSTRUCTIONS[int(local.integers(len(INSTRUCTIONS)))]
                stream = n % 3 == 2
                t0 = time.perf_counter()
                try:
                    if stream:
                        batches = [
                            list(local.integers(pool, size=int(local.integers(1, 5))))
                            for _ in range(3)
                        ]
                        results = list(
                            c.stream_scores((ins, [videos[i] for i in b]) for b in batches)
                        )
                        counts["lost"] += max(0, len(batches) - len(results))
                        for b, res in zip(batches, results, strict=False):
                            lost, wrong, err = check(ins, b, [s.reward for s in res.scores])
                            counts["lost"] += lost
                            counts["wrong"] += wrong
                            counts["rollouts"] += len(b)
                            worst = max(worst, err)
                    else:
                        picks = list(local.integers(pool, size=int(local.integers(1, 9))))
                        scores = c.score(ins, [videos[i] for i in picks])
                        lost, wrong, err = check(ins, picks, [s.reward for s in scores])
                        counts["lost"] += lost
                        counts["wrong"] += wrong
                        counts["rollouts"] += len(picks)
                        worst = max(worst, err)
                except RewardServiceError as e:
                    errors[e.code] = errors.get(e.code, 0) + 1
                mine.append(time.perf_counter() - t0)
        with lock:
            latencies.extend(mine)
            result.lost += counts["lost"]
            result.wrong += counts["wrong"]
            result.rollouts += counts["rollouts"]
            result.max_abs_error = max(result.max_abs_error, worst)
            for code, n in errors.items():
                result.errors[code] = result.errors.get(code, 0) + n

    def sample_rss(start: float) -> None:
        while server_pid is not None and not done.is_set():
            rss = rss_mib(server_pid).get("VmRSS")
            if rss is not None:
                result.rss_mib.append((round(time.perf_counter() - start, 2), rss))
            done.wait(0.5)

    start = time.perf_counter()
    sampler = threading.Thread(target=sample_rss, args=(start,), daemon=True)
    sampler.start()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    result.seconds = round(time.perf_counter() - start, 2)
    done.set()
    sampler.join()
    lat = sorted(latencies)
    if lat:
        result.latency_p50_ms = round(1e3 * statistics.median(lat), 1)
        result.latency_p99_ms = round(1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))], 1)
    result.max_abs_error = float(f"{result.max_abs_error:.3g}")
    return result


def plot(result: LoadResult, latencies_note: str, path: Path) -> None:
    """RSS over time, with the latency percentiles in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    if result.rss_mib:
        t, rss = zip(*result.rss_mib, strict=True)
        ax.plot(t, rss, label="server RSS")
    ax.set_xlabel("seconds")
    ax.set_ylabel("MiB")
    ax.set_title(latencies_note, fontsize=9)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--calls", type=int, default=50, help="calls per client")
    ap.add_argument("--tolerance", type=float, default=5e-3)
    ap.add_argument("--server-pid", type=int, default=None)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    r = run_load(
        args.addr, args.clients, args.calls, tolerance=args.tolerance, server_pid=args.server_pid
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "loadtest.json").write_text(json.dumps(asdict(r), indent=2) + "\n")
    note = (
        f"{r.calls} calls, {r.rollouts} rollouts from {r.clients} clients: lost {r.lost}, "
        f"wrong {r.wrong}; p50 {r.latency_p50_ms} ms, p99 {r.latency_p99_ms} ms"
    )
    plot(r, note, args.out / "loadtest.png")
    print(note)
    print(json.dumps({k: v for k, v in asdict(r).items() if k != "rss_mib"}, indent=2))
    return 0 if r.lost == 0 and r.wrong == 0 and not r.errors else 1


if __name__ == "__main__":
    raise SystemExit(main())
