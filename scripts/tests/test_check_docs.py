"""Tests of scripts/check_docs.py: it finds broken files and anchors, and the repo has none."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import check_docs


def git_repo(tmp_path: Path, files: dict[str, str]) -> Path:
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    return tmp_path


def test_slugs_follow_github() -> None:
    assert check_docs.slug("Results: a reward that generalises (issue 9)") == (
        "results-a-reward-that-generalises-issue-9"
    )
    assert check_docs.slug("Concept2Robot-style tasks and RL with DDPG + CEM (PyBullet)") == (
        "concept2robot-style-tasks-and-rl-with-ddpg--cem-pybullet"
    )
    assert check_docs.slug("The API (`proto/a/v1/reward.proto`)") == "the-api-protoav1rewardproto"


def test_finds_missing_files_and_anchors(tmp_path: Path) -> None:
    root = git_repo(
        tmp_path,
        {
            "README.md": (
                "# Top\n\n## Measured\n\n## Measured\n\n"
                "[ok](#measured) [ok2](#measured-1) [bad](#nowhere)\n"
                "[file](docs/a.md#part) [gone](docs/missing.md) ![img](docs/pic.png)\n"
                "[web](https://example.com/x) `[code](not/checked.md)`\n"
                "```\n[fenced](also/not/checked.md)\n# not a heading\n```\n"
            ),
            "docs/a.md": "# A\n\n## Part\n\n[back](../README.md#top) [up](../README.md#nope)\n",
        },
    )
    broken = check_docs.check(root)
    found = sorted((b.file.name, b.target, b.why) for b in broken)
    assert found == [
        ("README.md", "#nowhere", "no heading #nowhere"),
        ("README.md", "docs/missing.md", "no such file"),
        ("README.md", "docs/pic.png", "no such file"),
        ("a.md", "../README.md#nope", "no heading #nope"),
    ]


def test_the_repository_has_no_broken_links() -> None:
    broken = check_docs.check()
    assert broken == [], "\n".join(map(str, broken))
    # It did look: the README alone has dozens of relative links.
    assert sum(1 for _ in check_docs.links(check_docs.ROOT / "README.md")) > 30
