"""Merge episode directories into one, to train one model on several (hard links, no copies).

usage: python scripts/experiments/merge_episodes.py --out data/joint data/metaworld/randomized \
           data/c2r/train
       (--failures-only SRC / --successes-only SRC take only the failed / successful episodes of
       source SRC, which must be listed too)
(`adapt2reward_client.episodes.merge_datasets` does the work; rerunning it is cheap.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adapt2reward_client.episodes import EpisodeRecord, merge_datasets


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--failures-only", type=Path, action="append", default=[])
    ap.add_argument("--successes-only", type=Path, action="append", default=[])
    ap.add_argument("sources", type=Path, nargs="+")
    args = ap.parse_args(argv)
    fails = {p.resolve() for p in args.failures_only}
    wins = {p.resolve() for p in args.successes_only}
    missing = (fails | wins) - {p.resolve() for p in args.sources}
    if missing:
        ap.error(f"--*-only names sources not listed: {sorted(map(str, missing))}")

    def keep(src: Path, r: EpisodeRecord) -> bool:
        src = src.resolve()
        return not (src in fails and r.success) and not (src in wins and not r.success)

    counts = merge_datasets(args.sources, args.out, keep=keep)
    for src, n in counts.items():
        print(f"{src}: {n} episodes")
    print(f"{args.out}: {sum(counts.values())} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
