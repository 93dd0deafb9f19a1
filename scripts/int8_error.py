"""Where int8's error comes from, per matmul of the frame encoder: on real MetaWorld frames,
through the PyTorch reference (scripts/reference/dinov2_torch.py), the relative error of each
projection's output when its inputs are quantized per row (u8, as `--precision int8` does), its
weights per output channel (7 bits), both, both after SmoothQuant's migration calibrated on
the same frames or on noise images, and both with 8-bit weights (exact only with VNNI, which
sums u8 x s8 products in 32 bits). Prints the means over the 12 layers per projection.

torch (and pillow) are not project dependencies: run it with the benchmark's environment
(`/tmp/torch/bin/pip install pillow`, then
`/tmp/torch/bin/python scripts/int8_error.py --frames data/metaworld/heldout/frames`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
from dinov2_torch import EPS, HEADS, Dinov2

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])


def q_rows(x: torch.Tensor, levels: int = 255) -> torch.Tensor:
    """Each row onto 0..levels with its own scale and zero point ([min(x, 0), max(x, 0)])."""
    zero = torch.zeros(1)
    lo = torch.minimum(x.min(-1, keepdim=True).values, zero)
    hi = torch.maximum(x.max(-1, keepdim=True).values, zero)
    s = (hi - lo) / levels
    s[s == 0] = 1
    z = torch.round(-lo / s)
    return (torch.clamp(torch.round(x / s) + z, 0, levels) - z) * s


def q_weights(w: torch.Tensor, levels: int = 63) -> torch.Tensor:
    s = w.abs().max(1, keepdim=True).values / levels
    return torch.round(w / s).clamp(-levels, levels) * s


def projection_inputs(m: Dinov2, images: torch.Tensor) -> dict[tuple[int, str], torch.Tensor]:
    """The input rows of every layer's four projections."""
    w = m.w
    caps: dict[tuple[int, str], torch.Tensor] = {}
    x = F.conv2d(
        images,
        w["embeddings.patch_embeddings.projection.weight"],
        w["embeddings.patch_embeddings.projection.bias"],
        stride=14,
    )
    x = x.flatten(2).transpose(1, 2)
    x = torch.cat([w["embeddings.cls_token"].expand(x.shape[0], -1, -1), x], 1) + m.position
    for i in range(12):
        p = f"encoder.layer.{i}."
        b, n, d = x.shape
        h = F.layer_norm(x, (d,), w[p + "norm1.weight"], w[p + "norm1.bias"], EPS)
        caps[(i, "qkv")] = h.reshape(-1, d)
        a = p + "attention.attention."

        def heads(t: torch.Tensor, b: int = b, n: int = n, d: int = d) -> torch.Tensor:
            return t.reshape(b, n, HEADS, d // HEADS).transpose(1, 2)

        q, k, v = (
            heads(F.linear(h, w[a + t + ".weight"], w[a + t + ".bias"]))
            for t in ("query", "key", "value")
        )
        ctx = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        caps[(i, "out")] = ctx.reshape(-1, d)
        o = p + "attention.output.dense."
        x = x + F.linear(ctx, w[o + "weight"], w[o + "bias"]) * w[p + "layer_scale1.lambda1"]
        h = F.layer_norm(x, (d,), w[p + "norm2.weight"], w[p + "norm2.bias"], EPS)
        caps[(i, "fc1")] = h.reshape(-1, d)
        g = F.gelu(F.linear(h, w[p + "mlp.fc1.weight"], w[p + "mlp.fc1.bias"]))
        caps[(i, "fc2")] = g.reshape(-1, g.shape[-1])
        h = F.linear(g, w[p + "mlp.fc2.weight"], w[p + "mlp.fc2.bias"])
        x = x + h * w[p + "layer_scale2.lambda1"]
    return caps


def weight(m: Dinov2, i: int, name: str) -> torch.Tensor:
    p = f"encoder.layer.{i}."
    if name == "qkv":
        return torch.cat(
            [m.w[p + f"attention.attention.{t}.weight"] for t in ("query", "key", "value")]
        )
    return m.w[
        p + {"out": "attention.output.dense", "fc1": "mlp.fc1", "fc2": "mlp.fc2"}[name] + ".weight"
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=Path, default=Path("data/metaworld/heldout/frames"))
    ap.add_argument(
        "--weights",
        type=Path,
        default=Path.home() / ".cache/adapt2reward/backbones/dinov2-small.safetensors",
    )
    ap.add_argument("--images", type=int, default=16)
    args = ap.parse_args()
    m = Dinov2(args.weights, 84, 112).eval()
    files = sorted(args.frames.glob("*.png"))
    files = files[:: max(1, len(files) // args.images)][: args.images]
    imgs = []
    for f in files:
        first = np.asarray(Image.open(f).convert("RGB"))[:120]  # the strip's first frame
        im = Image.fromarray(first).resize((112, 84), Image.BILINEAR)
        x = (np.asarray(im).astype(np.float32) / 255.0 - MEAN) / STD
        imgs.append(torch.tensor(x.transpose(2, 0, 1), dtype=torch.float32))
    real = torch.stack(imgs)
    noise = torch.randn(real.shape, generator=torch.Generator().manual_seed(0))
    rows: dict[str, list[list[float]]] = {}
    with torch.no_grad():
        on_real, on_noise = projection_inputs(m, real), projection_inputs(m, noise)
        for key, x in on_real.items():
            i, name = key
            w = weight(m, i, name)
            y = x @ w.T

            def err(xs: torch.Tensor, ws: torch.Tensor, y: torch.Tensor = y) -> float:
                return float((xs @ ws.T - y).norm() / y.norm())

            both = err(q_rows(x), q_weights(w))
            smoothed = []
            for cal in (on_real[key], on_noise[key]):
                s = (cal.abs().max(0).values / w.abs().max(0).values).sqrt().clamp(min=1e-5)
                smoothed.append(err(q_rows(x / s), q_weights(w * s)))
            s8 = err(q_rows(x), q_weights(w, 127))
            rows.setdefault(name, []).append(
                [err(q_rows(x), w), err(x, q_weights(w)), both, *smoothed, s8]
            )
    print(f"{len(files)} frames; relative error of each projection's output, mean of 12 layers")
    print("projection  inputs u8  weights s7  both   smoothed(real)  smoothed(noise)  s8 weights")
    for name, v in rows.items():
        a = np.array(v).mean(0)
        print(
            f"{name:<10}  {a[0]:.4f}     {a[1]:.4f}      {a[2]:.4f} {a[3]:.4f}          "
            f"{a[4]:.4f}           {a[5]:.4f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
