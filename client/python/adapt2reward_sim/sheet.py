"""The contact-sheet layout both simulator packages share: rows are tasks, columns scene
variants, each cell a pair of frames (first | last) under a label saying whether the episode
met the task's criterion."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

_LABEL_H = 14
_ROW_LABEL_W = 150
_GAP = 4


def wrap(text: str, width: int) -> list[str]:
    """``text`` broken into lines of at most ``width`` characters (at spaces)."""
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


def pair(first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Two frames side by side with a white gap."""
    h = first.shape[0]
    return np.concatenate([first, np.full((h, _GAP // 2, 3), 255, np.uint8), last], axis=1)


def compose(
    tasks: Sequence[str],
    variants: Sequence[str],
    cells: Mapping[tuple[str, str], np.ndarray],
    results: Mapping[tuple[str, str], bool],
    row_labels: Mapping[str, Sequence[str]],
    scale: int = 1,
) -> Image.Image:
    """The sheet of ``cells[task, variant]`` (equal-sized RGB arrays)."""
    h, cell_w = next(iter(cells.values())).shape[:2]
    width = _ROW_LABEL_W + len(variants) * (cell_w + _GAP)
    height = _LABEL_H + len(tasks) * (h + _LABEL_H + _GAP)
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for j, variant in enumerate(variants):
        x = _ROW_LABEL_W + j * (cell_w + _GAP)
        draw.text((x + 2, 1), f"{variant}  (first | last frame)", fill=(0, 0, 0), font=font)
    for i, task in enumerate(tasks):
        y = _LABEL_H + i * (h + _LABEL_H + _GAP)
        for k, line in enumerate(row_labels[task]):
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
    return sheet
