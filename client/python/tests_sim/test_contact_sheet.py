"""The contact-sheet command."""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from adapt2reward_sim.metaworld.contact_sheet import main


def test_contact_sheet_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "sheet.png"
    args = ["--out", str(out), "--tasks", "close_drawer", "poke_cup"]
    assert main([*args, "--variants", "train", "test3"]) == 0
    with Image.open(out) as img:
        assert img.format == "PNG"
        w, h = img.size
        # Two variants, each a pair of 180-wide frames; two task rows of 120-high frames.
        assert w > 2 * 2 * 180 and h > 2 * 120
        # Not blank: the frames are there.
        assert len(img.convert("RGB").getcolors(maxcolors=1 << 20) or []) > 100
