"""The load test, bounded: 8 clients x 12 calls (unary and streams, 1-8 rollouts, three
instructions) against the real server; every rollout's reward must equal its reference scored
alone (f32 server: to 1e-5), none lost, no errors, stream answers in order."""

from __future__ import annotations

from adapt2reward_client.loadtest import run_load


def test_concurrent_load_loses_and_corrupts_nothing(server_address: str) -> None:
    r = run_load(server_address, clients=8, calls_per_client=12, pool=12, tolerance=1e-5)
    assert r.calls == 96
    assert r.rollouts > 96
    assert r.errors == {}
    assert r.lost == 0
    assert r.wrong == 0, f"max |error| {r.max_abs_error}"
    assert r.latency_p99_ms >= r.latency_p50_ms > 0
