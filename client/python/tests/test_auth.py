"""Access control from Python. Bearer tokens: a server started with tokens refuses reward calls
without one (UNAUTHENTICATED) or with a wrong one, accepts each listed token, and keeps health
open for probes. TLS: a server with a certificate made in the test is reached by a client that
trusts its CA, and not by a plaintext one."""

from __future__ import annotations

import subprocess
from pathlib import Path

import grpc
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


def make_certs(d: Path) -> None:
    """A test CA and a server certificate it signed for localhost / 127.0.0.1 (openssl CLI)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-subj", "/CN=test CA")
    (d / "server.ext").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth\n"
    )
    run("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    run(
        "x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "server.ext",
    )  # fmt: skip


def test_tls_with_a_certificate_made_in_the_test(model_dir: Path, tmp_path: Path) -> None:
    make_certs(tmp_path)
    tls = ["--tls-cert", str(tmp_path / "server.pem"), "--tls-key", str(tmp_path / "server.key")]
    server = start_server(model_dir, tmp_path / "srv", tls, health_ca=tmp_path / "ca.pem")
    creds = grpc.ssl_channel_credentials(root_certificates=(tmp_path / "ca.pem").read_bytes())
    video = np.zeros((4, 42, 56, 3), dtype=np.uint8)
    try:
        with RewardClient(server.address, credentials=creds) as client:
            assert client.health() == "SERVING"
            assert len(client.score("closing drawer", [video])) == 1
        plain = RewardClient(server.address, retry=RetryPolicy(attempts=1), timeout=5)
        with plain, pytest.raises(RewardServiceError):
            plain.info()
    finally:
        stop_server(server)
