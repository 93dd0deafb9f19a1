"""``python -m adapt2reward_sim.metaworld.ranking``: how a served reward ranks the candidates a
visual-MPC plan actually sees. A plan of :mod:`adapt2reward_sim.vmpc` rolls out G candidates
from the trial's start state and executes the best-scored one, so closed-loop success is the
success of the top of each candidate set. This command rolls out the same candidate sets as
``metaworld.evaluate`` (same scenes, start states and proposals), scores them through the
server and writes, per trial, every candidate's reward, success probability, oracle score and
outcome (``sets.jsonl``, resumable), and per task and variant (``ranking.csv``/``ranking.md``):

- ``top1``: the share of sets whose best-scored candidate succeeds (what the planner gets);
- ``floor``: the share of successful candidates (what a random pick gets on average);
- ``auc``: the mean over sets with both outcomes of the ROC-AUC within the set;

each by the reward and by the success probability.

With ``--sheet`` it also saves, for the first trials, a contact sheet of the best-scored
candidates beside the set's successes (PNG), to see what the reward prefers.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.sampling import sample_indices

from ..evaluate import Trial, trial_config
from ..vmpc import PlanConfig, proposals, rollout_many
from .evaluate import make_env
from .sweep import roc_auc
from .tasks import get_task


@dataclass
class CandidateSet:
    task: str
    variant: str
    seed: int
    trial: int
    rewards: list[float]
    success_probability: list[float]
    oracle: list[float]
    success: list[bool]

    def key(self) -> tuple[str, str, int, int]:
        return (self.task, self.variant, self.seed, self.trial)


def top1(values: Sequence[float], success: Sequence[bool]) -> bool:
    """Whether the best-scored candidate succeeds."""
    return bool(success[int(np.argmax(values))])


def within_auc(values: Sequence[float], success: Sequence[bool]) -> float:
    """ROC-AUC of `values` over one set's successes and failures (NaN without both)."""
    pos = [v for v, ok in zip(values, success, strict=True) if ok]
    neg = [v for v, ok in zip(values, success, strict=True) if not ok]
    return roc_auc(pos, neg)


def _mean_auc(group: Sequence[CandidateSet], field: str) -> tuple[float, int]:
    """The mean within-set AUC of a score field over the sets that have both outcomes."""
    aucs = [within_auc(getattr(s, field), s.success) for s in group]
    aucs = [a for a in aucs if not np.isnan(a)]
    return (float(np.mean(aucs)) if aucs else float("nan")), len(aucs)


def summarise(sets: Sequence[CandidateSet]) -> list[dict[str, object]]:
    """One row per (task, variant): top-1 success by reward and by success probability, the
    floor, the mean within-set AUC, and the sets counted."""
    rows: list[dict[str, object]] = []
    for task, variant in sorted({(s.task, s.variant) for s in sets}):
        group = [s for s in sets if s.task == task and s.variant == variant]
        auc_reward, both = _mean_auc(group, "rewards")
        auc_prob, _ = _mean_auc(group, "success_probability")
        rows.append(
            {
                "task": task,
                "variant": variant,
                "sets": len(group),
                "top1_reward": float(np.mean([top1(s.rewards, s.success) for s in group])),
                "top1_success_probability": float(
                    np.mean([top1(s.success_probability, s.success) for s in group])
                ),
                "floor": float(np.mean([np.mean(s.success) for s in group])),
                "auc_reward": auc_reward,
                "auc_success_probability": auc_prob,
                "sets_with_both": both,
            }
        )
    return rows


def write_tables(rows: Sequence[dict[str, object]], out: Path) -> None:
    if not rows:
        return
    with (out / "ranking.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        cells = [f"{v:.3f}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    (out / "ranking.md").write_text("\n".join(lines) + "\n")


def load_sets(path: Path) -> list[CandidateSet]:
    if not path.is_file():
        return []
    return [CandidateSet(**json.loads(line)) for line in path.read_text().splitlines() if line]


def candidate_set(
    client: RewardClient,
    task: str,
    variant: str,
    seed: int,
    trial: int,
    cfg: PlanConfig,
) -> tuple[CandidateSet, list[np.ndarray]]:
    """The first round of ``metaworld.evaluate``'s plan for this trial, scored."""
    env = make_env(task, variant, seed, trial)
    # The plan's first draws of this trial, as run_trials and plan_and_execute make them.
    rng = np.random.default_rng(trial_config(cfg, Trial(task, variant, seed, trial)).seed)
    state = env.save_state()
    frame_ids = sample_indices(cfg.sampling, cfg.frames, cfg.frames_per_video)
    cands = np.clip(proposals(rng, cfg, (cfg.frames, cfg.steps_per_frame, env.action_dim)), -1, 1)
    out = rollout_many(env, state, cands, frame_ids, cfg.steps_per_frame)
    videos = [v for v, _, _ in out]
    oracle = [float(o) for _, o, _ in out]
    success = [bool(ok) for _, _, ok in out]
    scores = client.score(get_task(task).instruction, videos, sample=False)
    s = CandidateSet(
        task=task,
        variant=variant,
        seed=seed,
        trial=trial,
        rewards=[float(x.reward) for x in scores],
        success_probability=[
            float(x.success_probability if x.success_probability is not None else x.reward)
            for x in scores
        ],
        oracle=oracle,
        success=success,
    )
    return s, videos


def served_plan(addr: str, candidates: int, proposal: str) -> tuple[RewardClient, PlanConfig]:
    """A client of the server at `addr` (once healthy) and the first round of a 60-frame plan of
    `candidates` `proposal` candidates, sampled as the served model asks (`ModelInfo`)."""
    client = RewardClient(addr, timeout=600)
    client.wait_for_health(timeout=120)
    info = client.info()
    cfg = PlanConfig(
        candidates=candidates,
        frames=60,
        frames_per_video=info.frames_per_trajectory,
        sampling=int(info.sampling),
        proposal=proposal,
    )
    return client, cfg


def save_sheet(s: CandidateSet, videos: Sequence[np.ndarray], path: Path, k: int = 4) -> None:
    """Rows of the k best-scored candidates, then up to k of the set's successes (best first):
    each row the candidate's frames side by side, a green or red bar for its outcome."""
    from PIL import Image

    order = list(np.argsort(-np.asarray(s.rewards)))
    wins = [i for i in order if s.success[i]][:k]
    rows = []
    for i in [*order[:k], *wins]:
        frames = np.concatenate(list(videos[i]), axis=1)
        bar = np.zeros((6, frames.shape[1], 3), np.uint8)
        bar[:, :, 1 if s.success[i] else 0] = 255
        rows.append(np.concatenate([bar, frames], axis=0))
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--tasks", nargs="+", default=["close_drawer"])
    ap.add_argument("--variants", nargs="+", default=["test1", "test2", "test3"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--trials", type=int, default=8, help="trials per task, variant and seed")
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--proposal", choices=["uniform", "smooth"], default="uniform")
    ap.add_argument("--sheet", type=int, default=0, help="contact sheets of this many sets")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    client, cfg = served_plan(args.addr, args.candidates, args.proposal)
    path = args.out / "sets.jsonl"
    sets = load_sets(path)
    done = {s.key() for s in sets}
    todo = [
        (t, v, sd, i)
        for t in args.tasks
        for v in args.variants
        for sd in args.seeds
        for i in range(args.trials)
    ]
    sheets = 0
    with path.open("a") as f:
        for n, (t, v, sd, i) in enumerate(todo):
            if (t, v, sd, i) in done:
                continue
            s, videos = candidate_set(client, t, v, sd, i, cfg)
            f.write(json.dumps(s.__dict__) + "\n")
            f.flush()
            sets.append(s)
            if sheets < args.sheet:
                save_sheet(s, videos, args.out / f"sheet-{t}-{v}-s{sd}-t{i}.png")
                sheets += 1
            print(
                f"[{n + 1}/{len(todo)}] {t} {v} seed {sd} trial {i}: top-1 "
                f"{'success' if top1(s.rewards, s.success) else 'failure'}, "
                f"floor {np.mean(s.success):.2f}, AUC {within_auc(s.rewards, s.success):.2f}",
                file=sys.stderr,
                flush=True,
            )
    rows = summarise(sets)
    write_tables(rows, args.out)
    print((args.out / "ranking.md").read_text())
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
