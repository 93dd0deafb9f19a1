"""Side-by-side: the service's frame encoder against PyTorch on the same DINOv2-S weights, in
one run, alternating systems every repeat, on a VMPC-shaped batch (N rollouts x T frames at the
model's image size). The frame encoder is where the time goes (>95% of a request's FLOPs).

  1. parity: tokens of the same 8 frames from `a2r bench --dump-tokens` (f32, bf16) and from
     PyTorch eager fp32 (scripts/reference/dinov2_torch.py); max |difference| printed;
  2. timing, alternating: PyTorch eager fp32, PyTorch bf16 autocast (unless
     --skip-torch-bf16: without bf16 hardware it is several times slower than fp32), `a2r
     bench --frame-encoder-only` in f32, bf16 and/or int8 (and the full model: frame encoder,
     temporal encoder, heads, reward); medians and the ratios.

torch is not a project dependency: install it in its own environment for this benchmark
(`python -m venv /tmp/torch && /tmp/torch/bin/pip install torch==2.15.0 numpy safetensors`)
and run this script with that interpreter: `/tmp/torch/bin/python scripts/bench_torch.py`.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
from dinov2_torch import Dinov2

ROOT = Path(__file__).resolve().parents[1]
A2R = ROOT / "target" / "release" / "a2r"


def synthetic(n: int, h: int, w: int) -> np.ndarray:
    """The input `a2r bench` builds: value i of the flat [n, 3, h, w] array is (i % 251) /
    125 - 1."""
    i = np.arange(n * 3 * h * w, dtype=np.int64)
    return ((i % 251).astype(np.float32) / 125.0 - 1.0).reshape(n, 3, h, w)


def a2r_bench(model_dir: Path, args: list[str]) -> dict[str, float]:
    out = subprocess.run(
        [str(A2R), "bench", "--model-dir", str(model_dir), *args],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    times = {}
    for line in out.splitlines():
        m = re.match(r"\s*(\S+): median ([0-9.]+) s", line)
        if m:
            times[m.group(1)] = float(m.group(2))
    return times


def time_torch(model: Dinov2, x: torch.Tensor, chunk: int, bf16: bool) -> float:
    t0 = time.perf_counter()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for s in range(0, x.shape[0], chunk):
            model(x[s : s + chunk])
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model-dir", type=Path, default=ROOT / "models" / "adapt2reward-metaworld")
    ap.add_argument(
        "--weights",
        type=Path,
        default=Path.home() / ".cache/adapt2reward/backbones/dinov2-small.safetensors",
    )
    ap.add_argument("--trajectories", type=int, default=300)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="write the figures here (JSON)")
    ap.add_argument(
        "--service-precisions",
        default="f32,bf16",
        help="the service's paths to time: f32, bf16, bf16x3, int8 (bf16 and bf16x3 need "
        "AVX512-BF16 or AMX-BF16; `a2r bench` refuses them elsewhere)",
    )
    ap.add_argument(
        "--skip-torch-bf16",
        action="store_true",
        help="leave PyTorch's bf16 autocast out (on CPUs without bf16 units it is slower "
        "than fp32)",
    )
    args = ap.parse_args()
    paths = [p for p in args.service_precisions.split(",") if p]
    if not paths or any(p not in ("f32", "bf16", "bf16x3", "int8") for p in paths):
        ap.error(
            f"--service-precisions takes f32, bf16, bf16x3, int8; got {args.service_precisions!r}"
        )
    # The full model in the fastest path asked for.
    full_path = next(p for p in ("bf16", "int8", "bf16x3", "f32") if p in paths)
    torch.set_num_threads(args.threads)
    cfg = json.loads((args.model_dir / "model.json").read_text())["config"]
    h, w = cfg["image_height"], cfg["image_width"]
    n = args.trajectories * args.frames
    model = Dinov2(args.weights, h, w).eval()
    x = torch.from_numpy(synthetic(n, h, w))

    with tempfile.TemporaryDirectory() as tmp:
        dump = Path(tmp) / "tokens"
        a2r_bench(
            args.model_dir,
            [
                *("--trajectories", "2", "--repeats", "1", "--precision", ",".join(paths)),
                *("--frame-encoder-only", "--dump-tokens", str(dump)),
            ],
        )
        with torch.inference_mode():
            ref = model(x[:8]).numpy()
            with torch.autocast("cpu", dtype=torch.bfloat16):
                ref16 = model(x[:8]).float().numpy()
        parity = {}
        for name in paths:
            ours = np.fromfile(dump.with_suffix("." + name), dtype="<f4").reshape(ref.shape)
            parity[f"service {name} vs torch fp32"] = float(np.abs(ours - ref).max())
        parity["torch bf16 autocast vs torch fp32"] = float(np.abs(ref16 - ref).max())
    for k, v in parity.items():
        print(f"parity: max |tokens difference| {k}: {v:.2e}")

    common = ["--trajectories", str(args.trajectories), "--repeats", "1"]
    common += ["--chunk", str(args.chunk)]
    runs: dict[str, list[float]] = {}
    for r in range(args.repeats):
        runs.setdefault("torch fp32", []).append(time_torch(model, x, args.chunk, False))
        if not args.skip_torch_bf16:
            runs.setdefault("torch bf16 autocast", []).append(
                time_torch(model, x, args.chunk, True)
            )
        encoder_only = [*common, "--precision", ",".join(paths), "--frame-encoder-only"]
        ours = a2r_bench(args.model_dir, encoder_only)
        for name in paths:
            runs.setdefault(f"service {name}", []).append(ours[name])
        full = a2r_bench(args.model_dir, [*common, "--precision", full_path])
        runs.setdefault(f"service {full_path}, full model", []).append(full[full_path])
        print(f"repeat {r}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in runs.items()))
    med = {k: statistics.median(v) for k, v in runs.items()}
    print(
        f"\n{args.trajectories} x {args.frames} frames at {w}x{h}, chunk {args.chunk}, "
        f"{args.threads} threads; median of {args.repeats}"
    )
    for k, v in med.items():
        print(f"  {k:<28} {v:7.2f} s  {n / v:7.1f} frames/s")
    ratios = {}
    if "f32" in paths:
        ratios["service f32 vs torch fp32"] = med["torch fp32"] / med["service f32"]
    for name in ("bf16", "int8"):
        if name in paths and "torch bf16 autocast" in med:
            ratios[f"service {name} vs torch bf16 autocast"] = (
                med["torch bf16 autocast"] / med[f"service {name}"]
            )
    for name in ("int8", "bf16x3"):
        if name in paths:
            ratios[f"service {name} vs torch fp32"] = med["torch fp32"] / med[f"service {name}"]
    for k, v in ratios.items():
        print(f"  speed-up, {k}: {v:.2f}x")
    if args.out:
        args.out.write_text(
            json.dumps(
                {
                    "parity": parity,
                    "runs": runs,
                    "median_s": med,
                    "speedup": ratios,
                    "trajectories": args.trajectories,
                    "frames": args.frames,
                    "image": [w, h],
                    "chunk": args.chunk,
                    "threads": args.threads,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
