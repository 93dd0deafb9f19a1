"""Check the relative links of the repository's Markdown files.

Every ``[text](target)`` and ``![alt](target)`` outside code whose target is not a URL must
name a file or folder that exists (relative to the Markdown file), and an ``#anchor`` must be
one of the headings of the file it points into (GitHub's slugs: lower case, punctuation
dropped, spaces as hyphens, repeats numbered). Run from anywhere:
``python scripts/check_docs.py`` prints each broken link and exits 1 if there is one.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"`+[^`]*`+")


@dataclass(frozen=True)
class BrokenLink:
    """A link whose target file or anchor does not exist."""

    file: Path
    line: int
    target: str
    why: str

    def __str__(self) -> str:
        rel = self.file.relative_to(ROOT) if self.file.is_relative_to(ROOT) else self.file
        return f"{rel}:{self.line}: ({self.target}) {self.why}"


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text (before repeats are numbered)."""
    text = INLINE_CODE.sub(lambda m: m.group(0).strip("`"), heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link's text only
    text = text.lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def lines_outside_code(text: str) -> Iterator[tuple[int, str]]:
    """(1-based number, line) of each line not inside a fenced code block."""
    fenced = False
    for number, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, line


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file, repeats numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    for _, line in lines_outside_code(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> Iterator[tuple[int, str]]:
    """(line, target) of each link outside code in a Markdown file."""
    for number, line in lines_outside_code(path.read_text(encoding="utf-8")):
        for m in LINK.finditer(INLINE_CODE.sub("", line)):
            yield number, m.group(1)


def check_file(path: Path, cache: dict[Path, set[str]]) -> list[BrokenLink]:
    """The broken relative links of one Markdown file."""
    broken = []
    for line, target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            broken.append(BrokenLink(path, line, target, "no such file"))
            continue
        if anchor and dest.suffix == ".md":
            if dest not in cache:
                cache[dest] = anchors(dest)
            if anchor not in cache[dest]:
                broken.append(BrokenLink(path, line, target, f"no heading #{anchor}"))
    return broken


def markdown_files(root: Path) -> list[Path]:
    """The Markdown files git tracks (or would: untracked but not ignored) under root."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "*.md"],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return [root / p for p in out.splitlines() if (root / p).is_file()]


def check(root: Path = ROOT) -> list[BrokenLink]:
    """Every broken relative link of the repository's Markdown files."""
    cache: dict[Path, set[str]] = {}
    broken: list[BrokenLink] = []
    for path in markdown_files(root):
        broken.extend(check_file(path, cache))
    return broken


def main() -> int:
    broken = check()
    for b in broken:
        print(b)
    print(f"{len(broken)} broken link(s)", file=sys.stderr)
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
