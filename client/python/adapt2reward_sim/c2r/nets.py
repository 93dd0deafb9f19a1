"""Small multilayer perceptrons in numpy with hand-written backpropagation and Adam, for the
one-step actor-critic of ``rl.py`` (a few thousand parameters; a deep-learning framework would
be most of the install for no speed gain at this size)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MLP:
    """``sizes[0]`` inputs, ReLU hidden layers, ``sizes[-1]`` outputs; ``tanh`` on the output
    when ``squash``."""

    sizes: tuple[int, ...]
    squash: bool = False
    seed: int = 0
    params: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.params:
            rng = np.random.default_rng(self.seed)
            for i, (a, b) in enumerate(zip(self.sizes[:-1], self.sizes[1:], strict=True)):
                last = i == len(self.sizes) - 2
                scale = 3e-3 if last else np.sqrt(2.0 / a)
                w = rng.normal(0.0, 1.0, (a, b)) * scale
                self.params += [w, np.zeros(b)]

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Outputs and the activations backward needs."""
        acts = [x]
        h = x
        n = len(self.params) // 2
        for i in range(n):
            h = h @ self.params[2 * i] + self.params[2 * i + 1]
            if i < n - 1:
                h = np.maximum(h, 0.0)
            acts.append(h)
        if self.squash:
            h = np.tanh(h)
            acts[-1] = h
        return h, acts

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.forward(x)[0]

    def backward(
        self, acts: list[np.ndarray], grad_out: np.ndarray
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """Gradients of the parameters and of the input, given d(loss)/d(output)."""
        n = len(self.params) // 2
        g = grad_out
        if self.squash:
            g = g * (1.0 - acts[-1] ** 2)
        grads: list[np.ndarray] = [np.zeros(0)] * len(self.params)
        for i in reversed(range(n)):
            if i < n - 1:
                g = g * (acts[i + 1] > 0)
            grads[2 * i] = acts[i].T @ g
            grads[2 * i + 1] = g.sum(axis=0)
            g = g @ self.params[2 * i].T
        return grads, g

    def state(self) -> dict[str, np.ndarray]:
        return {f"p{i}": p for i, p in enumerate(self.params)}

    def load(self, state: dict[str, np.ndarray]) -> None:
        self.params = [np.array(state[f"p{i}"]) for i in range(len(self.params))]


@dataclass
class Adam:
    lr: float
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    t: int = 0
    m: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)

    def step(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        if not self.m:
            self.m = [np.zeros_like(p) for p in params]
            self.v = [np.zeros_like(p) for p in params]
        self.t += 1
        b1, b2 = self.betas
        for p, g, m, v in zip(params, grads, self.m, self.v, strict=True):
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            mh = m / (1 - b1**self.t)
            vh = v / (1 - b2**self.t)
            p -= self.lr * mh / (np.sqrt(vh) + self.eps)
