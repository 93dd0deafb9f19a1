"""Merge episode directories into one, to train one model on several (hard links, no copies).

usage: python scripts/experiments/merge_episodes.py --out data/joint data/metaworld/randomized \
           data/c2r/train
       (--failures-only SRC / --successes-only SRC take only the failed / successful episodes of
       source SRC, which must be listed too; --in-sweep-range SRC keeps only the randomised
       episodes of SRC whose camera lies within the sweep's own range, azimuth ±120°, elevation
       -65°..-15°, distance 0.8-1.8 m, and every episode without a recorded scene)
(`adapt2reward_client.episodes.merge_datasets` does the work; rerunning it is cheap.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adapt2reward_sim.metaworld import appearance

from adapt2reward_client.episodes import EpisodeRecord, merge_datasets


def in_sweep_range(r: EpisodeRecord) -> bool:
    """Whether the episode's randomised camera lies within the sweep's range (True when it
    records no scene, e.g. the training camera's episodes)."""
    scene = r.metadata.get("scene")
    if not scene:
        return True
    return appearance.in_sweep_range(
        float(scene["azimuth_offset"]), float(scene["elevation"]), float(scene["distance"])
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--failures-only", type=Path, action="append", default=[])
    ap.add_argument("--successes-only", type=Path, action="append", default=[])
    ap.add_argument("--in-sweep-range", type=Path, action="append", default=[])
    ap.add_argument("sources", type=Path, nargs="+")
    args = ap.parse_args(argv)
    fails = {p.resolve() for p in args.failures_only}
    wins = {p.resolve() for p in args.successes_only}
    ranged = {p.resolve() for p in args.in_sweep_range}
    missing = (fails | wins | ranged) - {p.resolve() for p in args.sources}
    if missing:
        ap.error(
            f"--*-only / --in-sweep-range name sources not listed: {sorted(map(str, missing))}"
        )

    def keep(src: Path, r: EpisodeRecord) -> bool:
        src = src.resolve()
        if src in ranged and not in_sweep_range(r):
            return False
        return not (src in fails and r.success) and not (src in wins and not r.success)

    counts = merge_datasets(args.sources, args.out, keep=keep)
    for src, n in counts.items():
        print(f"{src}: {n} episodes")
    print(f"{args.out}: {sum(counts.values())} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
