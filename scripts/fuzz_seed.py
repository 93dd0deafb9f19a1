"""Seeds the fuzzers' corpora (fuzz/corpus/<target>/) from real inputs: ScoreRequests as the
Python client builds them (encoded PNG and JPEG frames, raw frames, packed trajectories) from
simulator-like frames, those frames alone, the committed model manifests and .npy videos.

    .venv/bin/python scripts/fuzz_seed.py        # then scripts/fuzz.sh
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "client" / "python"))

from adapt2reward_client._proto.adapt2reward.v1 import reward_pb2  # noqa: E402


def frames(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    """Smooth frames with a moving square, like a small rendered scene."""
    base = np.linspace(40, 200, w, dtype=np.float32)[None, :, None] * np.ones((h, 1, 3))
    out = np.repeat(base[None], n, 0).astype(np.uint8)
    for i in range(n):
        x = (i * 3) % max(1, w - 6)
        out[i, h // 3 : h // 3 + 6, x : x + 6] = rng.integers(0, 255, 3)
    return out


def encode(img: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt)
    return buf.getvalue()


def npy(video: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, video)
    return buf.getvalue()


def main() -> int:
    rng = np.random.default_rng(0)
    corpus = ROOT / "fuzz" / "corpus"
    for d in ("request", "frame", "manifest", "npy"):
        (corpus / d).mkdir(parents=True, exist_ok=True)
    n = 0
    for h, w in ((12, 16), (21, 28), (30, 40)):
        v = frames(rng, 4, h, w)
        png = [encode(f, "PNG") for f in v]
        jpg = [encode(f, "JPEG") for f in v]
        for k, blob in enumerate(png[:1] + jpg[:1]):
            (corpus / "frame" / f"{h}x{w}-{k}").write_bytes(blob)
        (corpus / "npy" / f"{h}x{w}.npy").write_bytes(npy(v))
        listed = [
            reward_pb2.Trajectory(frames=[reward_pb2.Frame(encoded=b) for b in png]),
            reward_pb2.Trajectory(frames=[reward_pb2.Frame(encoded=b) for b in jpg]),
            reward_pb2.Trajectory(
                frames=[
                    reward_pb2.Frame(raw=reward_pb2.RawImage(width=w, height=h, rgb8=f.tobytes()))
                    for f in v
                ]
            ),
            reward_pb2.Trajectory(
                packed=reward_pb2.PackedFrames(frames=4, height=h, width=w, rgb8=v.tobytes())
            ),
        ]
        for k, t in enumerate(listed):
            req = reward_pb2.ScoreRequest(instruction="closing drawer", trajectories=[t])
            (corpus / "request" / f"{h}x{w}-{k}").write_bytes(req.SerializeToString())
            n += 1
        both = reward_pb2.ScoreRequest(instruction="pushing box onto book", trajectories=listed)
        (corpus / "request" / f"{h}x{w}-all").write_bytes(both.SerializeToString())
    for m in sorted((ROOT / "models").glob("*/model.json")):
        (corpus / "manifest" / m.parent.name).write_bytes(m.read_bytes())
    print(f"seeded {corpus}: {n + 3} requests (4 per size and 1 with all four kinds)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
