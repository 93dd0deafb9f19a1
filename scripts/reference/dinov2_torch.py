"""PyTorch reference of the frame encoder (DINOv2-S on the HF names, from the same
safetensors file the service loads), for the side-by-side benchmark (scripts/bench_torch.py).
torch is installed only for that benchmark (never in CI): see docs/serving.md.

It is written as a PyTorch user would write it: eager nn.functional ops, torch's own
scaled_dot_product_attention, the position grid resized bicubically once (as the service does).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

HEADS = 6
EPS = 1e-6
PATCH = 14


class Dinov2(torch.nn.Module):
    """DINOv2-S: images [B, 3, H, W] (normalised) → tokens [B, 1 + P, 384] after the last
    LayerNorm."""

    def __init__(self, weights: Path, height: int, width: int) -> None:
        super().__init__()
        w = load_file(str(weights))
        self.w = {k: v.float() for k, v in w.items()}
        self.layers = sum(1 for k in w if k.endswith(".norm1.weight"))
        pos = self.w["embeddings.position_embeddings"]
        g = math.isqrt(pos.shape[1] - 1)
        gh, gw = height // PATCH, width // PATCH
        grid = pos[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
        self.position = torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], 1)

    def layer(self, x: torch.Tensor, i: int) -> torch.Tensor:
        p = f"encoder.layer.{i}."
        w = self.w
        b, n, d = x.shape
        h = F.layer_norm(x, (d,), w[p + "norm1.weight"], w[p + "norm1.bias"], EPS)
        a = p + "attention.attention."

        def heads(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(b, n, HEADS, d // HEADS).transpose(1, 2)

        q = heads(F.linear(h, w[a + "query.weight"], w[a + "query.bias"]))
        k = heads(F.linear(h, w[a + "key.weight"], w[a + "key.bias"]))
        v = heads(F.linear(h, w[a + "value.weight"], w[a + "value.bias"]))
        ctx = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        o = p + "attention.output.dense."
        x = x + F.linear(ctx, w[o + "weight"], w[o + "bias"]) * w[p + "layer_scale1.lambda1"]
        h = F.layer_norm(x, (d,), w[p + "norm2.weight"], w[p + "norm2.bias"], EPS)
        h = F.gelu(F.linear(h, w[p + "mlp.fc1.weight"], w[p + "mlp.fc1.bias"]))
        h = F.linear(h, w[p + "mlp.fc2.weight"], w[p + "mlp.fc2.bias"])
        return x + h * w[p + "layer_scale2.lambda1"]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        w = self.w
        x = F.conv2d(
            images,
            w["embeddings.patch_embeddings.projection.weight"],
            w["embeddings.patch_embeddings.projection.bias"],
            stride=PATCH,
        )
        x = x.flatten(2).transpose(1, 2)
        cls = w["embeddings.cls_token"].expand(x.shape[0], -1, -1)
        x = torch.cat([cls, x], 1) + self.position
        for i in range(self.layers):
            x = self.layer(x, i)
        return F.layer_norm(x, (x.shape[-1],), w["layernorm.weight"], w["layernorm.bias"], EPS)
