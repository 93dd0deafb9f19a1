"""Helpers of the end-to-end tests: run the real a2r-server, compare scores, make videos."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest

from adapt2reward_client import RewardClient, TrajectoryScore

REPO_ROOT = Path(__file__).resolve().parents[3]
# The committed default model (manifest + adapter; backbones from `a2r fetch-backbones`).
DEFAULT_MODEL = REPO_ROOT / "models" / "adapt2reward-metaworld"
SERVER_START_TIMEOUT_S = 120.0
SHUTDOWN_TIMEOUT_S = 30.0
_ADDR_RE = re.compile(r"^[0-9.]+:[0-9]+$|^\[[0-9a-fA-F:]+\]:[0-9]+$")


def init_tiny_model(out: Path, seed: int | None = None, extra: Sequence[str] = ()) -> Path:
    """Write a tiny random-weight model (mechanics only) to ``out`` with ``a2r init-model
    --tiny``, failing the test with the command's output if it does not."""
    args = ["init-model", "--tiny", "--out", str(out)]
    if seed is not None:
        args += ["--seed", str(seed)]
    args += list(extra)
    run_a2r(args)
    if not out.is_dir():
        pytest.fail(f"a2r {' '.join(args)} exited 0 but wrote no model to {out}", pytrace=False)
    return out


def run_a2r(args: Sequence[str]) -> str:
    """Run ``a2r ARGS`` and return its stdout, failing the test with the command's output if it
    fails."""
    cmd = [str(find_binary("a2r")), *args]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        pytest.fail(
            f"{' '.join(cmd)} failed with {result.returncode}:\n{result.stdout}\n{result.stderr}",
            pytrace=False,
        )
    return result.stdout


def bin_dir() -> Path:
    env = os.environ.get("A2R_BIN_DIR")
    return Path(env) if env else REPO_ROOT / "target" / "release"


def find_binary(name: str) -> Path:
    path = bin_dir() / name
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.fail(
            f"{name} not found at {path}: run `cargo build --release --workspace` in {REPO_ROOT} "
            "(or point A2R_BIN_DIR at a folder holding a2r and a2r-server)",
            pytrace=False,
        )
    return path


def _tail(path: Path, limit: int = 4000) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "<no log>"
    return text[-limit:]


@dataclass
class ServerProcess:
    address: str
    process: subprocess.Popen[bytes]
    log: Path


def start_server(
    model_dir: Path,
    workdir: Path,
    extra_args: Sequence[str] = (),
    address: str = "127.0.0.1:0",
    health_ca: Path | None = None,
) -> ServerProcess:
    """Start ``a2r-server`` on ``address`` (default: an ephemeral port) and wait until it is
    SERVING (over TLS trusting ``health_ca`` when the server speaks TLS; its address is then
    ``localhost:PORT``, the name its certificate is for)."""
    server = find_binary("a2r-server")
    workdir.mkdir(parents=True, exist_ok=True)
    addr_file = workdir / "bound-addr"
    log = workdir / "server.log"
    cmd = [
        str(server),
        "--addr",
        address,
        "--bound-addr-file",
        str(addr_file),
        "--model-dir",
        str(model_dir),
        # Metrics on a port of their own per server: tests run servers side by side.
        "--metrics-addr",
        "127.0.0.1:0",
        *extra_args,
    ]
    with log.open("wb") as log_file:
        process = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        address = ""
        while time.monotonic() < deadline:
            if process.poll() is not None:
                pytest.fail(
                    f"a2r-server exited with {process.returncode} before binding "
                    f"({' '.join(cmd)}):\n{_tail(log)}",
                    pytrace=False,
                )
            if addr_file.is_file():
                text = addr_file.read_text().strip()
                if _ADDR_RE.match(text):
                    address = text
                    break
            time.sleep(0.05)
        if not address:
            pytest.fail(
                f"a2r-server wrote no address to {addr_file} within {SERVER_START_TIMEOUT_S} s:\n"
                f"{_tail(log)}",
                pytrace=False,
            )
        credentials = None
        if health_ca is not None:
            address = "localhost:" + address.rsplit(":", 1)[1]
            credentials = grpc.ssl_channel_credentials(root_certificates=health_ca.read_bytes())
        with RewardClient(address, credentials=credentials) as client:
            try:
                client.wait_for_health(timeout=SERVER_START_TIMEOUT_S)
            except TimeoutError as err:
                pytest.fail(f"{err}\n{_tail(log)}", pytrace=False)
    except BaseException:
        process.kill()
        process.wait()
        raise
    return ServerProcess(address, process, log)


def stop_server(server: ServerProcess) -> None:
    """SIGTERM the server and check that it exits with code 0 within 30 s."""
    process = server.process
    if process.poll() is not None:
        pytest.fail(
            f"a2r-server died during the tests with {process.returncode}:\n{_tail(server.log)}",
            pytrace=False,
        )
    process.send_signal(signal.SIGTERM)
    try:
        code = process.wait(timeout=SHUTDOWN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        pytest.fail(
            f"a2r-server did not exit within {SHUTDOWN_TIMEOUT_S} s of SIGTERM:\n"
            f"{_tail(server.log)}",
            pytrace=False,
        )
    assert code == 0, f"a2r-server exited with {code} after SIGTERM:\n{_tail(server.log)}"


class VideoFactory:
    """Random uint8 videos of shape (frames, height, width, 3) from the test's generator."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def __call__(self, frames: int = 60, height: int = 120, width: int = 180) -> np.ndarray:
        return self.rng.integers(0, 256, size=(frames, height, width, 3), dtype=np.uint8)


TOL = 1e-5


def assert_scores_close(a: TrajectoryScore, b: TrajectoryScore, tol: float = TOL) -> None:
    assert a.reward == pytest.approx(b.reward, abs=tol)
    if a.success_probability is None or b.success_probability is None:
        assert a.success_probability is None and b.success_probability is None
    else:
        assert a.success_probability == pytest.approx(b.success_probability, abs=tol)
    assert len(a.failure_similarities) == len(b.failure_similarities)
    for x, y in zip(a.failure_similarities, b.failure_similarities, strict=True):
        assert x == pytest.approx(y, abs=tol)


def blank_except(video: np.ndarray, keep: Sequence[int]) -> np.ndarray:
    """A copy of ``video`` with every frame outside ``keep`` set to black."""
    out = video.copy()
    mask = np.ones(len(video), dtype=bool)
    mask[list(keep)] = False
    out[mask] = 0
    return out
