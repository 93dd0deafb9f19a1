"""The charts the simulator tools write, in matplotlib (off-screen, the Agg backend): grouped
bars with optional error whiskers (success tables) and moving-average curves (learning curves).
Each PNG is written to a temporary name and renamed, so a reader never sees half a file."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _pyplot():  # noqa: ANN202 (matplotlib's module)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig: object, ax: object, path: Path, title: str) -> None:
    """Title, legend, layout, then the PNG written atomically."""
    if title:
        ax.set_title(title, fontsize=9)  # type: ignore[attr-defined]
    ax.legend(fontsize=7)  # type: ignore[attr-defined]
    fig.tight_layout()  # type: ignore[attr-defined]
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part.png")
    fig.savefig(tmp)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    tmp.replace(path)


def grouped_bars(
    groups: Sequence[str],
    series: Mapping[str, Sequence[float]],
    path: Path,
    *,
    title: str = "",
    ylabel: str = "success %",
    errors: Mapping[str, Sequence[float]] | None = None,
    ylim: tuple[float, float] = (0.0, 100.0),
) -> None:
    """One group of bars per entry of ``groups``, one bar per series (NaN: no bar)."""
    plt = _pyplot()
    names = list(series)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.5 + 0.3 * len(groups) * max(1, len(names))), 4.0))
    width = 0.8 / max(1, len(names))
    x = np.arange(len(groups))
    for i, n in enumerate(names):
        err = None if errors is None or n not in errors else np.asarray(errors[n], float)
        ax.bar(
            x + (i - (len(names) - 1) / 2) * width,
            np.asarray(series[n], float),
            width,
            yerr=err,
            capsize=2,
            label=n,
        )
    ax.set_xticks(x, list(groups), fontsize=7, rotation=25, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_ylim(*ylim)
    _finish(fig, ax, path, title)


def moving_average_curves(
    series: Mapping[str, Sequence[float]],
    path: Path,
    *,
    window: int = 32,
    title: str = "",
    xlabel: str = "episode",
    ylim: tuple[float, float] | None = (-0.05, 1.05),
) -> None:
    """Each series smoothed by a moving average of ``window`` points, against its index."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for name, values in series.items():
        v = np.asarray(values, float)
        k = max(1, min(window, len(v)))
        ax.plot(np.arange(k, len(v) + 1), np.convolve(v, np.ones(k) / k, "valid"), label=name)
    ax.set_xlabel(xlabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    _finish(fig, ax, path, title)
