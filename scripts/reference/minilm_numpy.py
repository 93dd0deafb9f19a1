"""Independent reference for the text-encoder parity test: all-MiniLM-L6-v2 sentence
embeddings in plain numpy (BERT forward, masked mean pooling, L2 normalisation), tokenised by
the Python `tokenizers` package from the shipped tokenizer.json.

Usage: minilm_numpy.py WEIGHTS TOKENIZER SENTENCES_JSON OUTPUT_F32
OUTPUT_F32 receives float32 (N, 384).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file
from tokenizers import Tokenizer

LAYERS, HEADS, EPS = 6, 12, 1e-12
_erf = np.vectorize(math.erf)


def layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + EPS) * w + b


def gelu(x: np.ndarray) -> np.ndarray:
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def embed(w: dict[str, np.ndarray], ids: list[int]) -> np.ndarray:
    n = len(ids)
    x = (
        w["embeddings.word_embeddings.weight"][ids]
        + w["embeddings.position_embeddings.weight"][:n]
        + w["embeddings.token_type_embeddings.weight"][0]
    )
    x = layer_norm(x, w["embeddings.LayerNorm.weight"], w["embeddings.LayerNorm.bias"])
    d = x.shape[-1]
    dh = d // HEADS
    for i in range(LAYERS):
        p = f"encoder.layer.{i}."

        def lin(name: str, h: np.ndarray, p: str = p) -> np.ndarray:
            return h @ w[p + name + ".weight"].T + w[p + name + ".bias"]

        q = lin("attention.self.query", x).reshape(n, HEADS, dh).transpose(1, 0, 2)
        k = lin("attention.self.key", x).reshape(n, HEADS, dh).transpose(1, 0, 2)
        v = lin("attention.self.value", x).reshape(n, HEADS, dh).transpose(1, 0, 2)
        s = q @ k.transpose(0, 2, 1) / math.sqrt(dh)
        s = np.exp(s - s.max(-1, keepdims=True))
        s /= s.sum(-1, keepdims=True)
        ctx = (s @ v).transpose(1, 0, 2).reshape(n, d)
        x = layer_norm(
            x + lin("attention.output.dense", ctx),
            w[p + "attention.output.LayerNorm.weight"],
            w[p + "attention.output.LayerNorm.bias"],
        )
        h = gelu(lin("intermediate.dense", x))
        x = layer_norm(
            x + lin("output.dense", h),
            w[p + "output.LayerNorm.weight"],
            w[p + "output.LayerNorm.bias"],
        )
    e = x.mean(0)
    return e / np.linalg.norm(e)


def main(argv: list[str]) -> int:
    weights = {k: v.astype(np.float64) for k, v in load_file(argv[1]).items()}
    tok = Tokenizer.from_file(argv[2])
    tok.no_padding()
    sentences = json.loads(Path(argv[3]).read_text())
    out = np.stack([embed(weights, tok.encode(s).ids) for s in sentences]).astype("<f4")
    out.tofile(argv[4])
    print(f"numpy reference: {out.shape}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
