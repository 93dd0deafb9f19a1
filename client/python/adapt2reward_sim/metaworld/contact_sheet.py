"""A contact sheet of every task in every scene variant: the scripted expert's first and last
frame, labelled with the task, the variant and whether the episode met the task's criterion.

Usage (from ``client/python``)::

    python -m adapt2reward_sim.metaworld.contact_sheet --out sheet.png [--seed 0] [--scale 1]

Rows are tasks, columns are variants; each cell holds the first and the last frame side by side.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.metaworld.tasks import TASKS
from adapt2reward_sim.metaworld.variants import VARIANTS
from adapt2reward_sim.sheet import compose, pair, wrap


def build_contact_sheet(
    tasks: Sequence[str] = tuple(TASKS),
    variants: Sequence[str] = VARIANTS,
    seed: int = 0,
    scene_seed: int = 0,
    scale: int = 1,
    log: bool = False,
) -> tuple[Image.Image, dict[tuple[str, str], bool]]:
    """The sheet and, per (task, variant), whether the expert's episode succeeded."""
    results: dict[tuple[str, str], bool] = {}
    cells: dict[tuple[str, str], np.ndarray] = {}
    for task in tasks:
        for variant in variants:
            t0 = time.perf_counter()
            with MetaWorldTaskEnv(task, variant, scene_seed=scene_seed) as env:
                last = env.frames_per_episode
                ep = env.run_expert(seed, render=[0, last])
            assert ep.frames is not None
            cells[task, variant] = pair(ep.frames[0], ep.frames[-1])
            results[task, variant] = ep.success
            if log:
                dt = time.perf_counter() - t0
                print(f"{task:24s} {variant:6s} success={ep.success} ({dt:.2f}s)", file=sys.stderr)

    labels = {
        t: [t, f"[{TASKS[t].env_name}]", *wrap(f'"{TASKS[t].instruction}"', 24)] for t in tasks
    }
    return compose(tasks, variants, cells, results, labels, scale), results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="output PNG")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (initial jitter)")
    parser.add_argument("--scene-seed", type=int, default=0, help="which set of test scenes")
    parser.add_argument("--scale", type=int, default=1, help="integer upscaling of the sheet")
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args(argv)
    sheet, results = build_contact_sheet(
        args.tasks, args.variants, args.seed, args.scene_seed, args.scale, log=True
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    failed = [f"{t}/{v}" for (t, v), ok in results.items() if not ok]
    print(f"wrote {args.out} ({sheet.width}x{sheet.height}); expert failures: {failed or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
