"""Summarise mined candidate sets (``metaworld.mine``'s ``sets-<task>.jsonl``): per file, the
sets, those with both outcomes, the served reward's top-1 successes and mean AUC within the
sets, and per group of candidates (the first round; with ``--cem``, the reward's CEM group and
the oracle's) the successes and the mean reward.

usage: python scripts/experiments/mined_summary.py docs/results/mined/round1-avx2/sets-*.jsonl
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from adapt2reward_sim.metaworld.ranking import within_auc

GROUPS = ("proposals", "reward_cem", "oracle_cem")


def summarise(path: Path) -> list[str]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    aucs: list[float] = []
    wins: list[float] = []
    top1 = 0
    per: dict[str, list[tuple[float, bool]]] = {g: [] for g in GROUPS}
    for r in rows:
        ok = np.asarray(r["success"], dtype=bool)
        rw = np.asarray(r["rewards"], dtype=np.float64)
        sizes = r.get("groups", {"proposals": len(rw)})
        at = 0
        for g in GROUPS:
            n = int(sizes.get(g, 0))
            per[g].extend(zip(rw[at : at + n].tolist(), ok[at : at + n].tolist(), strict=True))
            at += n
        a = within_auc(rw.tolist(), ok.tolist())
        if not np.isnan(a):
            aucs.append(a)
        wins.extend(rw[ok].tolist())
        top1 += bool(r["top1_success"])
    out = [
        f"{path.name}: {len(rows)} sets, {len(aucs)} with both outcomes, top-1 success "
        f"{top1}/{len(rows)}, AUC within sets (mean) {np.mean(aucs) if aucs else float('nan'):.2f}"
    ]
    for g in GROUPS:
        if per[g]:
            r = np.asarray([x for x, _ in per[g]])
            s = sum(ok for _, ok in per[g])
            out.append(
                f"   {g}: {len(r)} candidates, {s} successes ({100 * s / len(r):.1f} %), "
                f"mean reward {r.mean():.3f}"
            )
    out.append(f"   the successes' mean reward {np.mean(wins) if wins else float('nan'):.3f}")
    return out


def main(argv: list[str]) -> int:
    for p in argv:
        print("\n".join(summarise(Path(p))))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
