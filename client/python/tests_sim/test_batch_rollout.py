"""MuJoCo's C rollout of many candidates (``metaworld.batch_rollout``) against the serial
``vmpc.rollout`` over ``env.step``: the same frames bit for bit, the same outcomes (the cup
tasks' per-step tracks included), on 1 or 2 threads; the planner takes it unless told not to."""

from __future__ import annotations

import numpy as np
import pytest

from adapt2reward_sim.metaworld.env import MetaWorldTaskEnv
from adapt2reward_sim.vmpc import PlanConfig, oracle_reward, plan_and_execute, rollout, rollout_many

FRAME_IDS = [7, 22, 37, 52]


def _candidates(g: int, frames: int, seed: int) -> np.ndarray:
    # Piecewise-constant directed motions (as the planner's smooth proposals) so that some
    # candidates reach the drawer or the handle, plus iid uniform ones.
    rng = np.random.default_rng(seed)
    smooth = rng.uniform(-1, 1, (g // 2, 4, 1, 4))[:, (np.arange(frames) * 4) // frames]
    iid = rng.uniform(-1, 1, (g - g // 2, frames, 1, 4))
    return np.concatenate([smooth, iid])


@pytest.mark.parametrize(
    ("task", "variant", "start_frames"),
    [
        ("close_drawer", "train", 0),
        ("close_drawer", "test2", 5),
        ("move_faucet_handle", "test1", 3),
    ],
)
def test_batch_rollout_equals_the_serial_rollout(
    task: str, variant: str, start_frames: int
) -> None:
    env = MetaWorldTaskEnv(task, variant, scene_seed=1)
    env.reset(2)
    rng = np.random.default_rng(0)
    for _ in range(start_frames):
        env.step(rng.uniform(-1, 1, 4))
    state = env.save_state()
    frames = 60 - start_frames
    ids = [f - start_frames for f in FRAME_IDS if f >= start_frames] + [frames - 1]
    cands = _candidates(16, frames, seed=start_frames)
    serial = [rollout(env, state, a, ids, 1) for a in cands]
    batch = env.rollout_batch(state, cands, ids)
    assert len(batch) == len(serial) == 16
    for (v, o, ok), (bv, bo, bok) in zip(serial, batch, strict=True):
        assert v.shape == bv.shape == (len(ids), 120, 180, 3)
        assert np.array_equal(v, bv)
        assert bo == o
        assert bok == ok
    # The frames differ between candidates (the comparison is not of blank images), and the
    # outcomes are not all the same.
    assert len({v.tobytes() for v, _, _ in batch}) == 16
    assert len({round(o, 6) for _, o, _ in batch}) > 1
    # Two threads give the same results.
    two = MetaWorldTaskEnv(task, variant, scene_seed=1, rollout_threads=2)
    two.reset(2)
    two.restore_state(state)
    for (v, o, ok), (tv, to, tok) in zip(batch, two.rollout_batch(state, cands, ids), strict=True):
        assert np.array_equal(v, tv) and o == to and ok == tok
    # The env is back at the saved state: a serial rollout after it is unchanged.
    again = rollout(env, state, cands[3], ids, 1)
    assert np.array_equal(again[0], serial[3][0]) and again[1] == serial[3][1]


def test_some_drawer_candidates_succeed_and_some_fail_in_both_paths() -> None:
    env = MetaWorldTaskEnv("close_drawer", "train", scene_seed=0)
    env.reset(0)
    state = env.save_state()
    cands = _candidates(24, 60, seed=11)
    wins = [ok for _, _, ok in env.rollout_batch(state, cands, [])]
    assert wins == [rollout(env, state, a, [], 1)[2] for a in cands]
    assert 0 < sum(wins) < len(wins)


def test_the_planner_uses_it_where_the_task_allows() -> None:
    drawer = MetaWorldTaskEnv("close_drawer", "train")
    drawer.reset(1)
    cfg = PlanConfig(candidates=10, seed=3)
    res = plan_and_execute(drawer, "closing drawer", oracle_reward(), cfg)
    assert drawer._batch is not None and drawer._batch.candidates == 10
    # The executed (serial) rollout of the chosen candidate reproduces its batch score.
    assert res.oracle_of_best == res.best_reward

    serial = MetaWorldTaskEnv("push_cup_away", "train", batch_rollout=False)
    assert not serial.can_rollout_batch()
    serial.reset(1)
    state = serial.save_state()
    out = rollout_many(serial, state, _candidates(2, 60, seed=0), [7], 1)
    assert len(out) == 2 and serial._batch is None


def test_cup_tracks_match_the_serial_path() -> None:
    # Candidates that touch the cup and move it, and ones that do not: the criterion's inputs
    # (contact, displacement, closest approach) decide the outcome and the oracle score.
    env = MetaWorldTaskEnv("push_cup_away", "train", scene_seed=0)
    env.reset(0)
    state = env.save_state()
    cands = _candidates(24, 60, seed=5)
    batch = env.rollout_batch(state, cands, [])
    tracks = []
    for a, (_, o, ok) in zip(cands, batch, strict=True):
        _, so, sok = rollout(env, state, a, [], 1)
        tracks.append(env.track)
        assert o == so and ok == sok
    touched = [t.touched_cup for t in tracks]
    assert 0 < sum(touched) < len(touched)
    assert max(t.max_cup_displacement for t in tracks) > 0.01


def test_batch_rollout_refuses_what_does_not_fit() -> None:
    env = MetaWorldTaskEnv("close_drawer", "train")
    env.reset(0)
    env.step(np.zeros(4))
    state = env.save_state()
    with pytest.raises(RuntimeError, match="episode is over"):
        env.rollout_batch(state, np.zeros((2, 60, 1, 4)), [7])
    with pytest.raises(ValueError, match="frame ids"):
        env.rollout_batch(state, np.zeros((2, 10, 1, 4)), [10])
    with pytest.raises(ValueError, match="actions must be"):
        env.rollout_batch(state, np.zeros((2, 10, 4)), [1])
