"""The Concept2Robot-style tasks on the real simulator (PyBullet 3.2.7): every expert passes its
criterion in every variant and doing nothing fails; variants differ and are deterministic per
seed; collection writes labelled, resumable datasets; the one-step actor-critic's CEM improves
the critic's value over the actor's action; and an RL run against a real server learns an easy
task from the hand-crafted reward, recording the server's model id and rewards."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.c2r import FRAMES, HELDOUT_TASKS, TASKS, TRAIN_TASKS, VARIANTS, C2REnv
from adapt2reward_sim.c2r.rl import Agent, EnvPool, RLConfig
from adapt2reward_sim.c2r.tasks import decode_action, encode_action
from adapt2reward_sim.vmpc import PlanConfig, oracle_reward, plan_and_execute

_CLIENT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(_CLIENT / "tests"))
from helpers import init_tiny_model, start_server, stop_server  # noqa: E402

# Hover in place above the anchor with the gripper idle: no object moves.
NOTHING = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])


def test_sixteen_tasks_twelve_for_training() -> None:
    assert len(TASKS) >= 16
    assert len(TRAIN_TASKS) == 12 and len(HELDOUT_TASKS) >= 4
    assert not set(TRAIN_TASKS) & set(HELDOUT_TASKS)
    # The labels the paper's tables name are among them.
    names = {t.instruction for t in TASKS.values()}
    for label in (
        "pushing box from left to right",
        "pushing box onto book",
        "moving book up",
        "moving book down",
        "moving box away from box",
        "moving box closer to box",
        "dropping box onto book",
        "pushing box off book",
        "pushing cup from left to right",
        "pushing cup onto book",
        "moving box up",
        "moving box down",
    ):
        assert label in names


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_expert_passes_and_doing_nothing_fails(variant: str) -> None:
    failures = []
    for key in TASKS:
        env = C2REnv(key, variant)
        for seed in (0, 1):
            ep = env.run_expert(seed)
            if not ep.success:
                failures.append(f"{key}/{variant}/seed {seed}: expert {ep.outcome.values}")
            env.reset(seed)
            idle = env.run(NOTHING)
            # Held objects stay held when the gripper is idle: no task is passed by waiting.
            if idle.success:
                failures.append(f"{key}/{variant}/seed {seed}: doing nothing passed")
        env.close()
    assert not failures, failures


def test_action_encoding_round_trips() -> None:
    anchor = np.array([0.02, -0.05, 0.025])
    via, goal = np.array([0.0, -0.1, 0.03]), np.array([0.1, 0.0, 0.1])
    v2, g2, grip = decode_action(anchor, encode_action(anchor, via, goal, 1.0))
    assert np.allclose(v2, via) and np.allclose(g2, goal) and grip == 1.0


def test_variants_differ_and_are_deterministic() -> None:
    frames = {}
    for variant in VARIANTS:
        a, b = C2REnv("push_box_onto_book", variant), C2REnv("push_box_onto_book", variant)
        b.reset(5)
        b.run(b.expert_action())  # another episode first: history must not matter
        ea = a.run_expert(3, render=(1, 25, FRAMES))
        eb = b.run_expert(3, render=(1, 25, FRAMES))
        assert ea.frames is not None and eb.frames is not None
        assert ea.frames.shape == (3, 120, 160, 3) and ea.frames.dtype == np.uint8
        assert np.array_equal(ea.frames, eb.frames), variant
        assert ea.outcome.values == eb.outcome.values
        frames[variant] = ea.frames[0]
        a.close()
        b.close()
    for v in VARIANTS[1:]:
        changed = float(np.mean(np.any(frames[v] != frames["train"], axis=-1)))
        assert changed > 0.01, f"{v} looks like train ({100 * changed:.2f} % of pixels differ)"
    # Another seed is another scene.
    env = C2REnv("push_box_onto_book", "train")
    env.reset(3)
    s3 = env.state()["box"].pos
    env.reset(4)
    assert np.linalg.norm(env.state()["box"].pos - s3) > 1e-3


def test_viewpoint_labels_follow_the_camera() -> None:
    """ "Left to right" is the image's: in a turned camera the expert pushes along that
    camera's right, and the same push judged in the training camera's axes is not it."""
    env = C2REnv("push_box_left_to_right", "viewpoint")
    env.reset(2)
    right = env.axes.right
    assert abs(float(right @ np.array([0.0, 1.0]))) < 0.95  # turned by 25-40 degrees
    ep = env.run(env.expert_action())
    assert ep.success


def test_save_and_restore_replay_exactly() -> None:
    env = C2REnv("move_box_closer_to_box", "distractors")
    env.reset(1)
    state = env.save_state()
    env.step(env.expert_action())
    first = (env.success(), env.oracle_score(), env.render())
    env.restore_state(state)
    env.step(env.expert_action())
    assert env.success() == first[0] and env.oracle_score() == first[1]
    assert np.array_equal(env.render(), first[2])
    assert first[0] and first[1] == 1.0


def test_collect_writes_labelled_episodes_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "c2r"
    cmd = [sys.executable, "-m", "adapt2reward_sim.c2r.collect", "--out", str(out)]
    cmd += ["--tasks", "move_book_down", "--successes", "2", "--failures", "2", "--workers", "1"]
    subprocess.run(cmd, cwd=_CLIENT, check=True, capture_output=True, timeout=600)
    ds = EpisodeDataset.open(out)
    assert len(ds) == 4 and len(ds.successes()) == 2
    for r in ds:
        assert r.instruction == "moving book down" and r.frames == 12
        assert (r.height, r.width) == (120, 160)
        assert r.metadata["domain"] == "c2r" and len(r.metadata["action"]) == 7
        # The label is the criterion's: replaying the stored action gives it back.
        env = C2REnv("move_book_down")
        env.reset(r.seed)
        assert env.run(np.array(r.metadata["action"])).success == r.success
    # A rerun asking for more resumes: the first four stay, two more are added.
    cmd[cmd.index("--successes") + 1] = "3"
    cmd[cmd.index("--failures") + 1] = "3"
    subprocess.run(cmd, cwd=_CLIENT, check=True, capture_output=True, timeout=600)
    ds2 = EpisodeDataset.open(out)
    assert len(ds2) == 6
    assert {r.id for r in ds} <= {r.id for r in ds2}


def test_cem_improves_the_critics_value_over_the_actors_action() -> None:
    rng = np.random.default_rng(0)
    # Only the critic learns here (actor_lr 0): the actor lags it, as it does early in training.
    agent = Agent(9, 7, RLConfig(updates_per_batch=200, actor_lr=0.0))
    # A critic with a clear optimum away from where the untrained actor points.
    target = np.array([0.6, -0.4, 0.2, 0.5, 0.0, -0.3, 0.7])
    obs = rng.normal(0, 1, (512, 9))
    act = rng.uniform(-1, 1, (512, 7))
    rew = np.exp(-np.sum((act - target) ** 2, axis=1))
    agent.update(obs, act, rew, rng)
    gains = []
    for o in obs[:20]:
        a = agent.actor(o[None])[0]
        c = agent.cem(o, a, rng)
        gains.append(float(agent.q(o[None], c[None])[0] - agent.q(o[None], a[None])[0]))
    assert min(gains) >= 0.0  # CEM keeps the actor's action when it finds nothing better
    assert np.mean(gains) > 0.05
    # Action selection uses it: with CEM on, the actor's action is CEM's pick (before noise).
    o = obs[0]
    picked = agent.act(o, np.random.default_rng(5), 0.0, cem=True)
    assert np.array_equal(picked, agent.cem(o, agent.actor(o[None])[0], np.random.default_rng(5)))
    assert np.array_equal(agent.act(o, rng, 0.0, cem=False), agent.actor(o[None])[0])
    # And the critic learnt the shape: CEM's picks are nearer the optimum than the actor's.
    picks = np.stack([agent.cem(o, agent.actor(o[None])[0], rng) for o in obs[:20]])
    actor = agent.actor(obs[:20])
    assert (
        np.linalg.norm(picks - target, axis=1).mean()
        < np.linalg.norm(actor - target, axis=1).mean()
    )


def test_rl_learns_an_easy_task_against_a_real_server(tmp_path: Path) -> None:
    model = init_tiny_model(tmp_path / "tiny")
    server = start_server(model, tmp_path / "srv")
    try:
        out = tmp_path / "rl"
        cmd = [sys.executable, "-m", "adapt2reward_sim.c2r.rl", "--task", "move_book_down"]
        cmd += ["--reward", "handcrafted", "--server", server.address, "--episodes", "160"]
        cmd += ["--eval-trials", "40", "--workers", "2", "--out", str(out)]
        done = subprocess.run(cmd, cwd=_CLIENT, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
    finally:
        stop_server(server)
    run = json.loads((out / "run.json").read_text())
    info = json.loads((model / "model.json").read_text())
    assert run["model_id"] == info["model_id"] and run["reward"] == "handcrafted"
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 160
    # Every episode was also scored by the server (its reward logged beside the criterion's).
    assert all(np.isfinite(r["server_reward"]) for r in rows)
    assert len({round(r["server_reward"], 6) for r in rows}) > 10
    # Random actions pass about 40 % of the time (the first 64, the warm-up); the learnt
    # policy passes far more often on fresh seeds.
    warmup = np.mean([r["success"] for r in rows[:64]])
    result = json.loads((out / "eval.json").read_text())
    assert result["eval_success_rate"] >= warmup + 0.25, (warmup, result)
    assert (out / "curve.png").stat().st_size > 1000


def test_the_env_pool_builds_each_episodes_scene_once() -> None:
    pool = EnvPool("move_book_down", "train", 2)
    try:
        seeds = [11, 12, 13, 14, 15]
        obs = pool.observe(seeds)
        results = pool.rollout(seeds, np.tile(NOTHING, (5, 1)), (FRAMES,))
        # One reset per episode, at its observation; the rollout runs from that state.
        assert pool.resets() == 5
        # The same as a fresh env reset to the seed and run.
        env = C2REnv("move_book_down")
        for s, o, r in zip(seeds, obs, results, strict=True):
            env.reset(s)
            assert np.array_equal(env.observation(), o)
            ep = env.run(NOTHING, (FRAMES,))
            assert ep.success == r[0] and np.array_equal(ep.frames, r[2])
    finally:
        pool.close()


def test_rl_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "rl"
    cmd = [sys.executable, "-m", "adapt2reward_sim.c2r.rl", "--task", "move_book_down"]
    cmd += ["--reward", "handcrafted", "--episodes", "32", "--batch", "16", "--warmup", "16"]
    cmd += ["--eval-trials", "4", "--workers", "1", "--out", str(out)]
    subprocess.run(cmd, cwd=_CLIENT, check=True, capture_output=True, timeout=600)
    first = (out / "episodes.jsonl").read_text().splitlines()
    assert len(first) == 32
    cmd[cmd.index("--episodes") + 1] = "48"
    subprocess.run([*cmd, "--resume"], cwd=_CLIENT, check=True, capture_output=True, timeout=600)
    rows = (out / "episodes.jsonl").read_text().splitlines()
    # The 32 episodes are kept as they were and 16 more are added, numbered on.
    assert rows[:32] == first and len(rows) == 48
    assert [json.loads(r)["episode"] for r in rows] == list(range(48))


def test_the_metaworld_planner_runs_on_the_c2r_env_unchanged() -> None:
    """The PlanningEnv seam: visual MPC's code plans one goal action (a one-frame "sequence")
    from a saved state with the oracle, and executes the best candidate exactly."""
    env = C2REnv("move_book_down", "train")
    env.reset(7)
    cfg = PlanConfig(candidates=12, frames=1, frames_per_video=1, render=False, seed=3)
    res = plan_and_execute(env, env.instruction, oracle_reward(), cfg)
    assert len(res.rewards) == 12 and res.best_reward == max(res.rewards)
    assert res.oracle_of_best == pytest.approx(res.best_reward, abs=1e-12)
    # Random goal actions pass this task about 40 % of the time: among 12, the oracle's pick does.
    assert 0.0 < res.candidate_success_rate < 1.0
    assert res.success


def test_joint_table_means_each_domains_held_out_aucs(tmp_path: Path) -> None:
    from adapt2reward_sim.c2r import joint_table

    d = tmp_path / "m"
    (d / "metaworld").mkdir(parents=True)
    (d / "c2r").mkdir()
    (d / "sweep").mkdir()
    mw = [
        {"task": t, "variant": v, "auc": a}
        for t, v, a in [
            ("closing drawer", "train", 1.0),
            ("pushing cup from left to right", "train", 0.5),
            ("closing drawer", "test2", 0.25),
            ("opening drawer", "train", 0.0),  # not a target task: left out
        ]
    ]
    (d / "metaworld" / "report.json").write_text(json.dumps({"groups": mw}))
    seen, unseen = TASKS[TRAIN_TASKS[0]].instruction, TASKS[HELDOUT_TASKS[0]].instruction
    c2r = [
        {"task": seen, "variant": "train", "auc": 0.9},
        {"task": seen, "variant": "viewpoint", "auc": 0.6},
        {"task": unseen, "variant": "train", "auc": 0.4},
    ]
    (d / "c2r" / "report.json").write_text(json.dumps({"groups": c2r}))
    summary = {
        "a": {"camera_mean": 0.8, "band_mean": 0.7, "appearance_mean": 0.9},
        "b": {"camera_mean": 0.6, "band_mean": 0.5, "appearance_mean": 0.7},
    }
    (d / "sweep" / "run.json").write_text(json.dumps({"summary": summary}))
    row = joint_table.row("m", d)
    assert row["MetaWorld train"] == 0.75 and row["MetaWorld test2"] == 0.25
    assert np.isnan(float(row["MetaWorld test1"]))
    assert row["sweep cameras"] == pytest.approx(0.7)
    assert row["sweep held-out band"] == pytest.approx(0.6)
    assert row["C2R seen train"] == 0.9 and row["C2R seen viewpoint"] == 0.6
    assert row["C2R unseen train"] == 0.4 and np.isnan(float(row["C2R unseen objects"]))
    joint_table.write([row, joint_table.row("empty", tmp_path / "none")], tmp_path / "out")
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "| m | 0.750 | - | 0.250 |" in md
    assert (tmp_path / "out" / "summary.png").stat().st_size > 1000
