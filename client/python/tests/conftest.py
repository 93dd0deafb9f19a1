"""Fixtures that run the real Rust server (``a2r-server``) on a tiny random model.

The binaries are looked up in ``$A2R_BIN_DIR`` or ``<repo>/target/release/``; where they are
missing the fixtures fail (build them with ``cargo build --release --workspace``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import VideoFactory, init_tiny_model, start_server, stop_server

from adapt2reward_client import RewardClient


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random model (seed 7): T=4, failure pools for closing/opening drawer (K=3)."""
    return init_tiny_model(tmp_path_factory.mktemp("model") / "tiny", seed=7)


@pytest.fixture(scope="session")
def server_address(model_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Address ``127.0.0.1:PORT`` of a server with default limits, in f32: the mechanics tests
    compare one video scored in different batches exactly, and bf16 rounds with the batch
    (docs/serving.md)."""
    server = start_server(model_dir, tmp_path_factory.mktemp("server"), ["--precision", "f32"])
    yield server.address
    stop_server(server)


@pytest.fixture(scope="session")
def client(server_address: str) -> Iterator[RewardClient]:
    with RewardClient(server_address) as c:
        yield c


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator seeded from the test's name, so every test is reproducible."""
    seed = sum(request.node.name.encode())
    return np.random.default_rng(seed)


@pytest.fixture
def make_video(rng: np.random.Generator) -> VideoFactory:
    return VideoFactory(rng)
