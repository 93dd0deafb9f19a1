"""``metaworld.mine``: hard examples from a planner's candidate sets, scored by a real server."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.metaworld import mine
from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.vmpc import PlanConfig, rollout_many

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import init_tiny_model, start_server, stop_server


def test_choose_keeps_the_best_scored_failures_and_the_worst_scored_successes() -> None:
    scores = [0.9, 0.1, 0.5, 0.7, 0.3, 0.8]
    success = [False, True, False, True, True, False]
    picks = mine.choose(scores, success, keep=2)
    assert [(p.index, p.success, p.rank) for p in picks] == [
        (0, False, 0),
        (5, False, 1),
        (1, True, 5),
        (4, True, 4),
    ]
    # Fewer successes than asked for: all of them.
    assert [p.index for p in mine.choose(scores, [True] + [False] * 5, keep=3)] == [5, 3, 2, 0]


def test_positions_names_a_missing_frame() -> None:
    assert mine.positions([2, 7, 14, 17, 22], [7, 22]) == [1, 4]
    with pytest.raises(ValueError, match=r"frames \[8\]"):
        mine.positions([2, 7, 14], [7, 8])


def test_mine_writes_the_sets_picks_with_their_stored_frames_and_resumes(tmp_path: Path) -> None:
    """Two sets of 6 candidates: each kept episode is a candidate of its set with the label the
    criterion gave it, the kept failures are the set's best-scored ones by the served reward
    (rescored here from the stored frames at the sampled positions), and a rerun adds nothing."""
    model = init_tiny_model(tmp_path / "tiny", seed=3)
    server = start_server(model, tmp_path / "server")
    out = tmp_path / "hard"
    args = ["--addr", server.address, "--task", "close_drawer", "--sets", "2"]
    args += ["--candidates", "6", "--keep", "2", "--out", str(out)]
    try:
        assert mine.main(args) == 0
        sets = [json.loads(x) for x in (out / "sets-close_drawer.jsonl").read_text().splitlines()]
        assert [s["seed"] for s in sets] == [mine.set_seed(0, 0), mine.set_seed(0, 1)]
        data = EpisodeDataset.open(out)
        records = data.records
        assert len(records) == sum(len(s["picked"]) for s in sets) > 0
        with RewardClient(server.address) as c:
            for s in sets:
                kept = [r for r in records if r.seed == s["seed"]]
                # One set id per set: what the trainer's ranking loss groups by.
                assert {r.metadata["candidate_set"] for r in kept} == {
                    f"close_drawer-hard-{s['seed']}"
                }
                assert sorted(r.metadata["candidate"] for r in kept) == sorted(s["picked"])
                by_score = sorted(range(6), key=lambda i: -s["rewards"][i])
                best_fails = [i for i in by_score if not s["success"][i]][:2]
                worst_wins = [i for i in reversed(by_score) if s["success"][i]][:2]
                assert sorted(r.metadata["candidate"] for r in kept if not r.success) == sorted(
                    best_fails
                )
                assert sorted(r.metadata["candidate"] for r in kept if r.success) == sorted(
                    worst_wins
                )
                for r in kept:
                    assert r.success == s["success"][r.metadata["candidate"]]
                    frames = data.load_frames(r)
                    assert frames.shape[0] == 12 and r.source == mine.SOURCE
                    assert r.metadata["frames_after_action"][:3] == [3, 8, 15]
                    # Segment middles 8, 23, 38, 53 are stored frames 1, 4, 7, 10: the stored
                    # frames rescore to the score the set was ranked by.
                    score = c.score("closing drawer", [frames[[1, 4, 7, 10]]], sample=False)[0]
                    assert score.reward == pytest.approx(r.metadata["score"], abs=1e-4)
        assert mine.main(args) == 0
        assert len(EpisodeDataset.open(out).records) == len(records)
        assert len((out / "sets-close_drawer.jsonl").read_text().splitlines()) == 2
    finally:
        stop_server(server)


def test_refit_samples_around_the_best_scored_candidates() -> None:
    """The CEM refit's Gaussian sits on the elites: candidates at +0.5 scored high, the rest at
    -0.5 scored low, so the samples centre on +0.5 (the elites' spread is ~0 plus 1e-3)."""
    cands = np.concatenate([np.full((5, 3, 2, 4), 0.5), np.full((45, 3, 2, 4), -0.5)])
    scores = [1.0] * 5 + [0.0] * 45
    out = mine.refit(np.random.default_rng(0), cands, scores, 7, 0.1)
    assert out.shape == (7, 3, 2, 4)
    assert np.abs(out - 0.5).max() < 0.01


def test_mine_with_cem_groups_scores_the_whole_set(tmp_path: Path) -> None:
    """``--cem``: each set holds the first round, the reward's CEM group and the oracle's, all
    scored; the oracle group's first half is its last round's best by the oracle (its oracle
    scores, recomputed by rolling them out again, are at least the drawn half's), and the picks
    are made over the whole set."""
    model = init_tiny_model(tmp_path / "tiny", seed=3)
    server = start_server(model, tmp_path / "server")
    out = tmp_path / "cem"
    args = ["--addr", server.address, "--task", "push_cup_left_to_right", "--sets", "1"]
    args += ["--candidates", "4", "--keep", "3", "--proposal", "smooth", "--cem", "4"]
    args += ["--oracle-candidates", "8", "--oracle-rounds", "2", "--out", str(out)]
    try:
        assert mine.main(args) == 0
        (s,) = [
            json.loads(x)
            for x in (out / "sets-push_cup_left_to_right.jsonl").read_text().splitlines()
        ]
        assert s["groups"] == {"proposals": 4, "reward_cem": 4, "oracle_cem": 4}
        assert s["candidates"] == 12
        assert len(s["rewards"]) == len(s["success"]) == len(s["success_probability"]) == 12
        best_fails = [i for i in np.argsort(-np.asarray(s["rewards"])) if not s["success"][i]][:3]
        kept = EpisodeDataset.open(out).records
        assert sorted(r.metadata["candidate"] for r in kept if not r.success) == sorted(best_fails)
    finally:
        stop_server(server)

    # The oracle group on its own, from the same scene, state and generator as a set would use.
    env = MetaWorldTaskEnv("push_cup_left_to_right", "train", scene_seed=0)
    env.reset(5)
    state = env.save_state()
    cfg = PlanConfig(candidates=4, frames=60, frames_per_video=4, proposal="smooth")
    shape = (cfg.frames, cfg.steps_per_frame, env.action_dim)
    ref = mine.Refine(6, oracle_candidates=10, oracle_rounds=2)
    group = mine.oracle_group(env, state, np.random.default_rng(1), cfg, shape, ref)
    assert group.shape == (6, *shape)
    oracle = [o for _, o, _ in rollout_many(env, state, group, [], cfg.steps_per_frame)]
    assert min(oracle[:3]) >= max(oracle[3:])
