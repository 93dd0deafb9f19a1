"""Retries of idempotent calls while the server is unreachable: a server killed with SIGKILL
and restarted on the same port is waited for (RetryPolicy), calls resume with the same scores,
and without retries the same outage is an immediate UNAVAILABLE."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import start_server, stop_server

from adapt2reward_client import RetryPolicy, RewardClient, RewardServiceError


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_policy_delays_grow_and_are_capped() -> None:
    policy = RetryPolicy(attempts=5, initial_backoff=0.5, max_backoff=1.5, multiplier=2.0)
    assert list(policy.delays()) == [0.5, 1.0, 1.5, 1.5]
    assert list(RetryPolicy(attempts=1).delays()) == []
    with pytest.raises(ValueError):
        RetryPolicy(attempts=0)


def test_calls_retry_through_a_server_restart(model_dir: Path, tmp_path: Path) -> None:
    address = f"127.0.0.1:{free_port()}"
    server = start_server(model_dir, tmp_path / "first", address=address)
    videos = [np.full((4, 42, 56, 3), v, dtype=np.uint8) for v in (10, 200)]
    patient = RetryPolicy(attempts=40, initial_backoff=0.1, max_backoff=0.5)
    with (
        RewardClient(address, timeout=10.0, retry=patient) as client,
        RewardClient(address, timeout=10.0, retry=RetryPolicy(attempts=1)) as impatient,
    ):
        before = client.score("closing drawer", videos)
        impatient.info()
        server.process.kill()  # SIGKILL: no drain, the port just goes away
        server.process.wait()

        # Without retries the outage is an error at once.
        start = time.monotonic()
        with pytest.raises(RewardServiceError) as excinfo:
            impatient.score("closing drawer", videos)
        assert excinfo.value.code == "UNAVAILABLE"
        assert time.monotonic() - start < 5.0

        # With retries a call made during the outage completes once the server is back.
        result: dict[str, object] = {}

        def call() -> None:
            try:
                result["scores"] = client.score("closing drawer", videos)
            except Exception as e:  # reported by the assertion below
                result["error"] = e

        caller = threading.Thread(target=call)
        caller.start()
        time.sleep(1.0)
        assert caller.is_alive(), f"the call did not wait for the server: {result}"
        restarted = start_server(model_dir, tmp_path / "second", address=address)
        caller.join(timeout=60)
        assert not caller.is_alive()
        assert "error" not in result, result
        after = result["scores"]
        assert isinstance(after, list)
        for a, b in zip(before, after, strict=True):
            assert a.reward == pytest.approx(b.reward, abs=1e-5)
        stop_server(restarted)
