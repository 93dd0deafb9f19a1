"""Bearer-token access control from Python: a server started with tokens refuses reward calls
without one (UNAUTHENTICATED) or with a wrong one, accepts each listed token, and keeps health
open for probes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import start_server, stop_server

from adapt2reward_client import RetryPolicy, RewardClient, RewardServiceError


def test_tokens_guard_scoring_and_leave_health_open(model_dir: Path, tmp_path: Path) -> None:
    tokens = tmp_path / "tokens"
    tokens.write_text("# the lab's tokens\npy-token-1\npy-token-2\n")
    server = start_server(model_dir, tmp_path / "srv", ["--auth-tokens-file", str(tokens)])
    video = np.zeros((4, 42, 56, 3), dtype=np.uint8)
    once = RetryPolicy(attempts=1)
    try:
        with RewardClient(server.address, retry=once) as anonymous:
            assert anonymous.health() == "SERVING"
            with pytest.raises(RewardServiceError) as excinfo:
                anonymous.score("closing drawer", [video])
            assert excinfo.value.code == "UNAUTHENTICATED"
            assert "Bearer" in excinfo.value.details
        with RewardClient(server.address, retry=once, token="py-token-x") as wrong:
            with pytest.raises(RewardServiceError) as excinfo:
                wrong.info()
            assert excinfo.value.code == "UNAUTHENTICATED"
        for token in ("py-token-1", "py-token-2"):
            with RewardClient(server.address, retry=once, token=token) as client:
                assert len(client.score("closing drawer", [video])) == 1
                streamed = list(client.stream_scores([("closing drawer", [video])]))
                assert len(streamed) == 1 and len(streamed[0].scores) == 1
    finally:
        stop_server(server)
