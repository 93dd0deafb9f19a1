"""A contact sheet of every Concept2Robot-style task in every scene variant: the scripted
expert's first and last frame, labelled with the task, its split and whether the episode met
the task's criterion.

Usage (from ``client/python``)::

    python -m adapt2reward_sim.c2r.contact_sheet --out c2r_sheet.png [--seed 0] [--scale 1]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from adapt2reward_sim.c2r.env import FRAMES, C2REnv
from adapt2reward_sim.c2r.tasks import TASKS
from adapt2reward_sim.c2r.variants import VARIANTS
from adapt2reward_sim.sheet import compose, pair, wrap


def build_contact_sheet(
    tasks: Sequence[str] = tuple(TASKS),
    variants: Sequence[str] = VARIANTS,
    seed: int = 0,
    scale: int = 1,
    log: bool = False,
) -> tuple[Image.Image, dict[tuple[str, str], bool]]:
    """The sheet and, per (task, variant), whether the expert's episode succeeded."""
    results: dict[tuple[str, str], bool] = {}
    cells: dict[tuple[str, str], np.ndarray] = {}
    for variant in variants:
        for task in tasks:
            t0 = time.perf_counter()
            env = C2REnv(task, variant)
            env.reset(seed)
            first = env.render()
            ep = env.run(env.expert_action(), render=[FRAMES])
            env.close()
            assert ep.frames is not None
            cells[task, variant] = pair(first, ep.frames[-1])
            results[task, variant] = ep.success
            if log:
                dt = time.perf_counter() - t0
                print(f"{task:26s} {variant:11s} success={ep.success} ({dt:.2f}s)", file=sys.stderr)
    labels = {t: [t, f"[{TASKS[t].split}]", *wrap(f'"{TASKS[t].instruction}"', 24)] for t in tasks}
    return compose(tasks, variants, cells, results, labels, scale), results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="output PNG")
    parser.add_argument("--seed", type=int, default=0, help="episode seed")
    parser.add_argument("--scale", type=int, default=1, help="integer upscaling of the sheet")
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args(argv)
    sheet, results = build_contact_sheet(args.tasks, args.variants, args.seed, args.scale, True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    failed = [f"{t}/{v}" for (t, v), ok in results.items() if not ok]
    print(f"wrote {args.out} ({sheet.width}x{sheet.height}); expert failures: {failed or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
