"""``python -m adapt2reward_sim.metaworld.mine``: hard training examples from a planner's own
candidate sets, scored by the reward being trained (the planner's view, issue 9).

A visual-MPC plan executes the best-scored of its G candidates, so the failures that matter
are the ones the current reward scores *highest* among what a planner proposes, and the
successes that matter are the ones it scores *lowest*. ``metaworld.ranking`` measured that the
randomised-camera models rank the drawer's candidate sets backwards; no collected kind of
episode looks like those candidates, and adding random planner candidates to the training data
did not change the ranking. This command mines the sets instead: in randomised training scenes
(``appearance.random_scene``: never the held-out camera band or the test colour schemes, and
never the test variants' start states), it rolls out G planner proposals from one start state,
scores their sampled frames through the server, and writes

- the ``--keep`` best-scored failures of each set (hard negatives), and
- up to ``--keep`` of its worst-scored successes (hard positives),

as dataset episodes (source ``planner_hard``, variant ``randomized``) with the stored frames of
``collect`` (``--segment-frames``, default 3,8,15 of each segment), their set
(``candidate_set``: one scene and start state, what the trainer's ranking loss compares
within), rank and score within the set in the metadata. Labels are the task's criterion, as
everywhere. Sets are seeded by (``--seed``, set index) and recorded in ``sets.jsonl``, so a
rerun resumes.

``--cem N`` widens a set to what a CEM planner sees (the cup tasks: a set of first-round
proposals rarely holds a success, and in closed loop CEM climbs the reward to failures it
overrates). Two more groups of N candidates join the first round's, from the same start
state: N sampled from a CEM refit on the *served reward's* elites of the first round (the
candidates a planner would try next: where an overrated failure is found), and N from the end
of a CEM run on the *oracle* (``--oracle-candidates`` physics-only rollouts per round,
``--oracle-rounds`` rounds; of its last round the N/2 best by the oracle and N/2 others drawn
at random are rendered and scored): near-successes and successes. The picks are then made
over the whole set. Only the sampled frames are rendered to score; the kept candidates are rolled
out again with all stored frames (bit-identical, ``batch_rollout``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeWriter
from adapt2reward_client.sampling import sample_indices

from ..collection import open_writer
from ..vmpc import PlanConfig, cem_fit, proposals, rollout_many
from .appearance import oriented_task, random_scene
from .collect import parse_offsets, stored_frames_at
from .env import MetaWorldTaskEnv
from .ranking import served_plan
from .tasks import get_task

SOURCE = "planner_hard"
SET_SEED_BASE = 7_000_000
"""Set i of ``--seed`` s uses scene and start seed ``SET_SEED_BASE + s * 1_000_003 + i``: apart
from ``collect``'s attempt seeds and ``metaworld.evaluate``'s trial seeds."""


@dataclass(frozen=True)
class Refine:
    """``--cem``: the two CEM groups added to each set (see the module's header)."""

    candidates: int
    oracle_candidates: int = 200
    oracle_rounds: int = 3
    elite_fraction: float = 0.1


@dataclass(frozen=True)
class Pick:
    """One kept candidate of a set: its index, outcome, score and rank (0: best-scored)."""

    index: int
    success: bool
    score: float
    rank: int


def choose(scores: Sequence[float], success: Sequence[bool], keep: int) -> list[Pick]:
    """The ``keep`` best-scored failures and up to ``keep`` worst-scored successes."""
    order = [int(i) for i in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")]
    rank = {i: r for r, i in enumerate(order)}
    fails = [i for i in order if not success[i]][:keep]
    wins = [i for i in reversed(order) if success[i]][:keep]
    return [Pick(i, bool(success[i]), float(scores[i]), rank[i]) for i in fails + wins]


def set_seed(seed: int, index: int) -> int:
    return SET_SEED_BASE + seed * 1_000_003 + index


def positions(stored: Sequence[int], wanted: Sequence[int]) -> list[int]:
    """Where each of ``wanted`` (0-based env frames) is among ``stored``."""
    at = {f: k for k, f in enumerate(stored)}
    missing = [f for f in wanted if f not in at]
    if missing:
        raise ValueError(f"frames {missing} are not among the stored frames {list(stored)}")
    return [at[f] for f in wanted]


def refit(
    rng: np.random.Generator, cands: np.ndarray, score: Sequence[float], n: int, frac: float
) -> np.ndarray:
    """``n`` candidates from a Gaussian fitted to the best-``score``d ``frac`` of ``cands`` (as
    ``vmpc.plan_and_execute``'s CEM rounds), clipped to the action range."""
    k = max(2, int(frac * len(cands)))
    mean, std = cem_fit(cands[np.argsort(-np.asarray(score, dtype=np.float64), kind="stable")[:k]])
    return np.clip(rng.normal(mean, std, (n, *cands.shape[1:])), -1, 1)


def oracle_group(
    env: MetaWorldTaskEnv,
    state: object,
    rng: np.random.Generator,
    cfg: PlanConfig,
    shape: tuple[int, int, int],
    ref: Refine,
) -> np.ndarray:
    """``ref.candidates`` candidates from the last round of a physics-only CEM on the oracle:
    the best half by the oracle and the rest drawn at random from the others."""
    oracle_cfg = replace(cfg, candidates=ref.oracle_candidates)
    cands = np.clip(proposals(rng, oracle_cfg, shape), -1, 1)
    oracle: list[float] = []
    for r in range(ref.oracle_rounds):
        if r > 0:
            cands = refit(rng, cands, oracle, ref.oracle_candidates, ref.elite_fraction)
        oracle = [o for _, o, _ in rollout_many(env, state, cands, [], cfg.steps_per_frame)]
    order = np.argsort(-np.asarray(oracle, dtype=np.float64), kind="stable")
    best = min(ref.candidates // 2, len(order))
    drawn = min(ref.candidates - best, len(order) - best)
    rest = rng.choice(order[best:], size=drawn, replace=False)
    return cands[np.concatenate([order[:best], rest])]


def mine_set(
    client: RewardClient,
    env: MetaWorldTaskEnv,
    task: str,
    seed: int,
    cfg: PlanConfig,
    stored: Sequence[int],
    keep: int,
    field: str,
    ref: Refine | None = None,
) -> tuple[list[Pick], list[np.ndarray], dict[str, object]]:
    """One set: a random scene and start state, G proposals scored (with ``ref``, the two CEM
    groups too), the picks rolled out again with the stored frames. Returns the picks, their
    videos and the set's record."""
    scene = random_scene(seed)
    env.set_scene(scene.variant, scene.lighting)
    env.set_task(oriented_task(get_task(task), scene.variant.camera))
    env.reset(seed)
    state = env.save_state()
    rng = np.random.default_rng([seed, 0xA11])
    shape = (cfg.frames, cfg.steps_per_frame, env.action_dim)
    sampled = sample_indices(cfg.sampling, cfg.frames, cfg.frames_per_video)
    instruction = env.task.instruction
    groups: list[np.ndarray] = [np.clip(proposals(rng, cfg, shape), -1, 1)]
    success: list[bool] = []
    rewards: list[float] = []
    probs: list[float] = []
    # Filled in place as the groups are scored: what the refit and the picks rank by.
    ranked_by = rewards if field == "reward" else probs

    def score(cands: np.ndarray) -> None:
        out = rollout_many(env, state, cands, sampled, cfg.steps_per_frame)
        success.extend(bool(ok) for _, _, ok in out)
        scores = client.score(instruction, [v for v, _, _ in out], sample=False)
        rewards.extend(float(s.reward) for s in scores)
        probs.extend(
            float(s.success_probability if s.success_probability is not None else s.reward)
            for s in scores
        )

    score(groups[0])
    if ref is not None:
        groups.append(refit(rng, groups[0], ranked_by, ref.candidates, ref.elite_fraction))
        score(groups[1])
        groups.append(oracle_group(env, state, rng, cfg, shape, ref))
        score(groups[2])
    cands = np.concatenate(groups)
    picks = choose(ranked_by, success, keep)
    videos: list[np.ndarray] = []
    if picks:
        again = rollout_many(
            env, state, cands[[p.index for p in picks]], stored, cfg.steps_per_frame
        )
        for p, (video, _, ok) in zip(picks, again, strict=True):
            if ok != p.success:
                raise RuntimeError(f"set {seed}: candidate {p.index} replayed to another outcome")
            videos.append(video)
    sizes = [len(g) for g in groups]
    record: dict[str, object] = {
        "task": task,
        "seed": seed,
        "candidates": len(cands),
        "successes": int(sum(success)),
        "top1_success": bool(success[int(np.argmax(rewards))]),
        "picked": [p.index for p in picks],
        "rewards": rewards,
        "success_probability": probs,
        "success": success,
        "scene": scene.describe(),
    }
    if ref is not None:
        # Candidates [0, g0) are the first round, then the reward's CEM group, then the oracle's.
        record["groups"] = {"proposals": sizes[0], "reward_cem": sizes[1], "oracle_cem": sizes[2]}
    return picks, videos, record


def write_picks(
    writer: EpisodeWriter,
    task: str,
    seed: int,
    picks: Sequence[Pick],
    videos: Sequence[np.ndarray],
    stored: Sequence[int],
    field: str,
    scene: object,
) -> None:
    spec = get_task(task)
    set_id = f"{spec.key}-hard-{seed}"
    for p, video in zip(picks, videos, strict=True):
        eid = f"{set_id}-c{p.index:03d}"
        if eid in writer:
            continue
        writer.write(
            eid,
            np.ascontiguousarray(video, dtype=np.uint8),
            instruction=spec.instruction,
            success=p.success,
            source=SOURCE,
            variant="randomized",
            seed=seed,
            metadata={
                "task_key": spec.key,
                "candidate_set": set_id,
                "candidate": p.index,
                "rank": p.rank,
                "score": p.score,
                "scored_by": field,
                "frames_after_action": [f + 1 for f in stored],
                "scene": scene,
            },
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--task", required=True, help="task key or instruction")
    ap.add_argument("--sets", type=int, default=50)
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--keep", type=int, default=3, help="failures (and successes) kept per set")
    ap.add_argument("--proposal", choices=["uniform", "smooth"], default="uniform")
    ap.add_argument("--field", choices=["reward", "success_probability"], default="reward")
    ap.add_argument("--segment-frames", type=parse_offsets, default=[3, 8, 15])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--cem", type=int, default=0, help="candidates in each CEM group (0: the first round only)"
    )
    ap.add_argument("--oracle-candidates", type=int, default=200)
    ap.add_argument("--oracle-rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    ref = Refine(args.cem, args.oracle_candidates, args.oracle_rounds) if args.cem > 0 else None
    client, cfg = served_plan(args.addr, args.candidates, args.proposal)
    per_env = stored_frames_at(cfg.frames, cfg.frames_per_video, args.segment_frames)
    stored = [f - 1 for f in per_env]
    # Fails before any rollout if the stored frames would miss the ones the model samples.
    positions(stored, sample_indices(cfg.sampling, cfg.frames, cfg.frames_per_video))
    spec = get_task(args.task)
    env = MetaWorldTaskEnv(spec.key, "train", scene_seed=0)
    writer = open_writer(args.out)
    log = args.out / f"sets-{spec.key}.jsonl"
    done = set()
    if log.is_file():
        done = {json.loads(line)["seed"] for line in log.read_text().splitlines() if line}
    top1 = []
    with log.open("a") as f:
        for i in range(args.sets):
            seed = set_seed(args.seed, i)
            if seed in done:
                continue
            picks, videos, record = mine_set(
                client, env, spec.key, seed, cfg, stored, args.keep, args.field, ref
            )
            write_picks(writer, spec.key, seed, picks, videos, stored, args.field, record["scene"])
            f.write(json.dumps(record) + "\n")
            f.flush()
            top1.append(bool(record["top1_success"]))
            print(
                f"[{i + 1}/{args.sets}] {spec.key} set {seed}: {record['successes']}/"
                f"{record['candidates']} succeed, top-1 "
                f"{'success' if record['top1_success'] else 'failure'}, kept "
                f"{sum(not p.success for p in picks)} failures + {sum(p.success for p in picks)} "
                f"successes (top-1 so far {np.mean(top1):.2f})",
                file=sys.stderr,
                flush=True,
            )
    writer.close()
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
