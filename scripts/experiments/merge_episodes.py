"""Merge episode directories into one, to train one model on several (hard links, no copies).

usage: python scripts/experiments/merge_episodes.py --out data/joint data/metaworld/randomized \
           data/c2r/train
(`adapt2reward_client.episodes.merge_datasets` does the work; rerunning it is cheap.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adapt2reward_client.episodes import merge_datasets


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("sources", type=Path, nargs="+")
    args = ap.parse_args(argv)
    counts = merge_datasets(args.sources, args.out)
    for src, n in counts.items():
        print(f"{src}: {n} episodes")
    print(f"{args.out}: {sum(counts.values())} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
