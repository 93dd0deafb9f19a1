"""Visual MPC on the real simulator: candidates are rolled out from a saved state, the best by
the reward source is executed and its ground-truth success recorded; the evaluation command
writes its tables and resumes; the reward service is reached through the Python client."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from adapt2reward_client import TrajectoryScore
from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.vmpc import (
    REWARD_FIELDS,
    PlanConfig,
    RewardSource,
    RolloutPool,
    oracle_reward,
    plan_and_execute,
    proposals,
    rollout,
    server_reward,
)

_CLIENT_TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(_CLIENT_TESTS))
from helpers import init_tiny_model, start_server, stop_server  # noqa: E402


def _evaluate(out: Path, *args: str) -> None:
    """Runs the evaluation command with `args` into `out`."""
    cmd = [sys.executable, "-m", "adapt2reward_sim.metaworld.evaluate", *args, "--out", str(out)]
    cwd = Path(__file__).resolve().parents[1]
    subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True, timeout=600)


def test_oracle_plan_executes_the_best_candidate_exactly() -> None:
    env = MetaWorldTaskEnv("close_drawer", "train", scene_seed=0)
    env.reset(3)
    state = env.save_state()
    cfg = PlanConfig(candidates=12, frames=60, steps_per_frame=1, seed=1)
    res = plan_and_execute(env, "closing drawer", oracle_reward(), cfg)
    # The executed rollout reproduces the planned one: its oracle score is the best reward.
    assert res.oracle_of_best == pytest.approx(res.best_reward, abs=1e-12)
    assert res.best_reward == max(res.rewards)
    assert res.timing.simulation > 0 and res.timing.rendering > 0
    assert len(res.rewards) == 12
    # The candidates' success rate is the random floor on these candidates: if any succeeds,
    # the oracle's pick (the highest progress) is checked against it below.
    assert 0.0 <= res.candidate_success_rate <= 1.0
    assert res.candidate_success_rate in {k / 12 for k in range(13)}
    if res.candidate_success_rate == 1.0:
        assert res.success
    # Planning left the environment in the executed end state; restoring gives the start back.
    env.restore_state(state)
    video, _, _ = rollout(env, state, np.zeros((60, 1, 4)), [7, 22, 37, 52], 1)
    assert video.shape == (4, 120, 180, 3) and video.dtype == np.uint8


def test_smooth_proposals_and_unrendered_planning_give_the_same_choice() -> None:
    rng = np.random.default_rng(0)
    cfg = PlanConfig(candidates=5, proposal="smooth", proposal_segments=6)
    c = proposals(rng, cfg, (60, 1, 4))
    assert c.shape == (5, 60, 1, 4)
    # Piecewise constant: 6 blocks of 10 frames, each one action.
    assert np.array_equal(c[:, :10], np.repeat(c[:, :1], 10, axis=1))
    assert len({tuple(c[0, f, 0]) for f in range(60)}) == 6
    with pytest.raises(ValueError, match="proposal"):
        proposals(rng, PlanConfig(proposal="bogus"), (60, 1, 4))
    # An oracle that never looks at frames plans the same without rendering them.
    env = MetaWorldTaskEnv("close_drawer", "train", scene_seed=0)
    results = []
    for render in (True, False):
        env.reset(5)
        cfg = PlanConfig(candidates=6, seed=2, proposal="smooth", render=render)
        results.append(plan_and_execute(env, "closing drawer", oracle_reward(), cfg))
    assert results[0].rewards == results[1].rewards
    assert results[0].success == results[1].success
    assert results[0].timing.rendering > 0 and results[1].timing.rendering == 0
    env.close()


def test_evaluate_command_writes_tables_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    args = ("--source", "oracle", "--tasks", "close_drawer", "--variants", "train")
    args += ("--seeds", "0", "1", "--trials", "1", "--candidates", "6")
    _evaluate(out, *args)
    lines = (out / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 2
    assert {json.loads(line)["seed"] for line in lines} == {0, 1}
    assert "| oracle | close_drawer | train | 2 | 2 |" in (out / "success.md").read_text()
    assert (out / "success.csv").is_file() and (out / "success.png").stat().st_size > 0
    # A rerun finds both trials done and appends nothing.
    _evaluate(out, *args)
    assert len((out / "trials.jsonl").read_text().splitlines()) == 2
    # With the candidates rolled out in 2 worker processes per scene: the same trials.
    pooled = tmp_path / "eval-pooled"
    _evaluate(pooled, *args, "--workers", "2")
    assert (pooled / "trials.jsonl").read_text() == (out / "trials.jsonl").read_text()


def test_server_reward_source_through_the_client(tmp_path: Path) -> None:
    model = init_tiny_model(tmp_path / "tiny", seed=2)
    server = start_server(model, tmp_path / "server")
    try:
        out = tmp_path / "eval"
        args = ("--source", "server", "--addr", server.address, "--tasks")
        args += ("push_cup_left_to_right", "--variants", "test1", "--seeds", "0")
        _evaluate(out, *args, "--trials", "1", "--candidates", "8")
        rec = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
        assert rec["model_id"] == "a2r-tiny-untrained-seed2"
        assert rec["source"] == "server"
        assert isinstance(rec["success"], bool)
    finally:
        stop_server(server)


def test_streamed_candidates_get_the_rewards_of_one_request(tmp_path: Path) -> None:
    model = init_tiny_model(tmp_path / "tiny", seed=4)
    # f32: one rollout's reward must not depend on the batch it lands in (see the README).
    server = start_server(model, tmp_path / "server", extra_args=["--precision", "f32"])
    try:
        from adapt2reward_client import RewardClient
        from adapt2reward_sim.vmpc import StreamingServerReward

        env = MetaWorldTaskEnv("close_drawer", "train", scene_seed=0)
        with RewardClient(server.address) as client:
            reward = StreamingServerReward(client)
            results = []
            for chunk in (0, 3):
                env.reset(2)
                cfg = PlanConfig(candidates=7, seed=3, stream_chunk=chunk)
                results.append(plan_and_execute(env, "closing drawer", reward, cfg))
        env.close()
        one, streamed = results
        assert len(streamed.rewards) == 7
        assert streamed.rewards == pytest.approx(one.rewards, abs=1e-5)
        assert streamed.success == one.success
        assert streamed.timing.rendering > 0 and streamed.timing.scoring >= 0
    finally:
        stop_server(server)


def test_pooled_rollouts_give_the_serial_plan() -> None:
    """Candidates rolled out in 2 worker processes (their own environments, the state sent to
    them) give the same videos, oracle scores and choice as in this process."""
    seen: dict[str, list[float]] = {}

    def pixels_and_oracle(name: str) -> RewardSource:
        def score(_i: str, videos: Sequence[np.ndarray], oracle: Sequence[float]) -> np.ndarray:
            # A reward that depends on every pixel of every video, and on the oracle.
            r = np.array([float(v.astype(np.float64).mean()) for v in videos]) + np.asarray(oracle)
            seen.setdefault(name, []).extend(r.tolist())
            return r

        return score

    results = []
    with RolloutPool(functools.partial(MetaWorldTaskEnv, "close_drawer", "train"), 2) as pool:
        for name, p in (("serial", None), ("pooled", pool)):
            env = MetaWorldTaskEnv("close_drawer", "train", scene_seed=0)
            env.reset(5)
            cfg = PlanConfig(candidates=9, seed=4, cem_iterations=1, workers_chunk=2)
            results.append(plan_and_execute(env, "closing drawer", pixels_and_oracle(name), cfg, p))
            env.close()
    serial, pooled = results
    assert len(seen["pooled"]) == 18  # two rounds of 9
    assert seen["pooled"] == seen["serial"]
    assert pooled.rewards == serial.rewards and pooled.best_reward == serial.best_reward
    assert pooled.success == serial.success
    assert pooled.candidate_success_rate == serial.candidate_success_rate
    assert pooled.timing.simulation > 0 and pooled.timing.rendering > 0


def test_ranking_scores_the_candidate_sets_the_planner_sees(tmp_path: Path) -> None:
    """``metaworld.ranking`` rolls out each trial's first-round candidates as
    ``metaworld.evaluate`` does: its set's top-1 outcome is the trial's success, its share of
    successes the trial's candidate success rate, its best reward the trial's."""
    model = init_tiny_model(tmp_path / "tiny", seed=3)
    server = start_server(model, tmp_path / "server")
    try:
        common = ("--addr", server.address, "--tasks", "close_drawer", "--variants", "train")
        common += ("--seeds", "0", "--trials", "2", "--candidates", "6")
        _evaluate(tmp_path / "eval", "--source", "server", *common)
        out = tmp_path / "ranking"
        cmd = [sys.executable, "-m", "adapt2reward_sim.metaworld.ranking", *common]
        cmd += ["--sheet", "1", "--out", str(out)]
        cwd = Path(__file__).resolve().parents[1]
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True, timeout=600)
        trials = [
            json.loads(x) for x in (tmp_path / "eval" / "trials.jsonl").read_text().splitlines()
        ]
        sets = [json.loads(x) for x in (out / "sets.jsonl").read_text().splitlines()]
        assert [s["trial"] for s in sets] == [0, 1]
        for t, s in zip(sorted(trials, key=lambda t: t["trial"]), sets, strict=True):
            assert len(s["rewards"]) == 6 and len(s["success"]) == 6
            best = int(np.argmax(s["rewards"]))
            assert s["success"][best] == t["success"]
            assert float(np.mean(s["success"])) == pytest.approx(t["candidate_success_rate"])
            assert max(s["rewards"]) == pytest.approx(t["best_reward"], abs=1e-6)
        assert "| close_drawer | train | 2 |" in (out / "ranking.md").read_text()
        assert (out / "sheet-close_drawer-train-s0-t0.png").stat().st_size > 0
        # A rerun finds both sets done.
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True, timeout=600)
        assert len((out / "sets.jsonl").read_text().splitlines()) == 2
    finally:
        stop_server(server)


def test_the_planner_reads_the_field_it_is_asked_for() -> None:
    """``--reward-field``: the model's reward (whatever its rule), the similarity, or the
    success probability, which falls back to the similarity where there is no pool."""
    pooled = TrajectoryScore(
        reward=0.9, success_probability=0.9, failure_similarities=(0.1,), similarity=0.3
    )
    unpooled = TrajectoryScore(
        reward=0.4, success_probability=None, failure_similarities=(), similarity=0.4
    )
    assert [pooled.field(f) for f in REWARD_FIELDS] == pytest.approx([0.9, 0.3, 0.9])
    assert [unpooled.field(f) for f in REWARD_FIELDS] == pytest.approx([0.4] * 3)
    with pytest.raises(ValueError, match="unknown reward field 'v'"):
        server_reward(None, "v")  # type: ignore[arg-type]
