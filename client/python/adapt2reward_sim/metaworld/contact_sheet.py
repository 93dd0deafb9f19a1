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
from PIL import Image, ImageDraw, ImageFont

from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.metaworld.tasks import TASKS
from adapt2reward_sim.metaworld.variants import VARIANTS

_LABEL_H = 14
_ROW_LABEL_W = 150
_GAP = 4


def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default()


def _wrap(text: str, width: int) -> list[str]:
    words, lines, line = text.split(), [], ""
    for w in words:
        if len(line) + len(w) + 1 > width and line:
            lines.append(line)
            line = w
        else:
            line = f"{line} {w}".strip()
    if line:
        lines.append(line)
    return lines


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
    h = w = 0
    for task in tasks:
        for variant in variants:
            t0 = time.perf_counter()
            with MetaWorldTaskEnv(task, variant, scene_seed=scene_seed) as env:
                last = env.frames_per_episode
                ep = env.run_expert(seed, render=[0, last])
                h, w = env.height, env.width
            assert ep.frames is not None
            cells[task, variant] = np.concatenate(
                [ep.frames[0], np.full((h, _GAP // 2, 3), 255, np.uint8), ep.frames[-1]], axis=1
            )
            results[task, variant] = ep.success
            if log:
                dt = time.perf_counter() - t0
                print(f"{task:24s} {variant:6s} success={ep.success} ({dt:.2f}s)", file=sys.stderr)

    cell_w = 2 * w + _GAP // 2
    width = _ROW_LABEL_W + len(variants) * (cell_w + _GAP)
    height = _LABEL_H + len(tasks) * (h + _LABEL_H + _GAP)
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font = _font()
    for j, variant in enumerate(variants):
        x = _ROW_LABEL_W + j * (cell_w + _GAP)
        draw.text((x + 2, 1), f"{variant}  (first | last frame)", fill=(0, 0, 0), font=font)
    for i, task in enumerate(tasks):
        y = _LABEL_H + i * (h + _LABEL_H + _GAP)
        spec = TASKS[task]
        lines = [f"{task}", f"[{spec.env_name}]", *_wrap(f'"{spec.instruction}"', 24)]
        for k, line in enumerate(lines):
            draw.text((4, y + _LABEL_H + 2 + 11 * k), line, fill=(0, 0, 0), font=font)
        for j, variant in enumerate(variants):
            x = _ROW_LABEL_W + j * (cell_w + _GAP)
            ok = results[task, variant]
            colour = (0, 120, 0) if ok else (190, 0, 0)
            draw.text(
                (x + 2, y + 1), f"{variant}: {'success' if ok else 'FAIL'}", fill=colour, font=font
            )
            sheet.paste(Image.fromarray(cells[task, variant]), (x, y + _LABEL_H))
    if scale != 1:
        sheet = sheet.resize((width * scale, height * scale), Image.Resampling.NEAREST)
    return sheet, results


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
