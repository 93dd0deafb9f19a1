"""save_state/restore_state: replaying the same actions from a saved state is exact."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from adapt2reward_sim.metaworld import MetaWorldTaskEnv


def _physics(env: MetaWorldTaskEnv) -> np.ndarray:
    buf = np.empty(mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(env.model, env.data, buf, mujoco.mjtState.mjSTATE_INTEGRATION)
    return buf


@pytest.mark.parametrize("task", ["close_drawer", "move_faucet_handle", "poke_cup"])
def test_restore_reproduces_rollouts_exactly(task: str) -> None:
    rng = np.random.default_rng(11)
    with MetaWorldTaskEnv(task, "test1") as env:
        env.reset(3)
        for _ in range(12):
            env.step(env.expert_action())
        saved = env.save_state()
        prev_obs = env.metaworld_env._prev_obs.copy()
        candidates = [rng.uniform(-1, 1, size=(48, 4)) for _ in range(2)]
        candidates.append(np.stack([env.expert_action()] * 48))  # a third: the expert's
        first: list[tuple[np.ndarray, np.ndarray, bool]] = []
        for actions in candidates:
            env.restore_state(saved)
            assert env.frame == 12
            assert np.array_equal(env.metaworld_env._prev_obs, prev_obs)
            ep = env.run(actions, render=[12, 24, 36, 60])
            assert ep.frames is not None and ep.frame_indices == (12, 24, 36, 60)
            first.append((ep.frames, _physics(env), ep.success))
        # Replay in another order, after another episode in between: identical results.
        env.reset(4)
        env.run(np.zeros((60, 4)), render=False)
        for actions, (frames, physics, success) in reversed(
            list(zip(candidates, first, strict=True))
        ):
            env.restore_state(saved)
            ep = env.run(actions, render=[12, 24, 36, 60])
            assert ep.frames is not None
            assert np.array_equal(ep.frames, frames)
            assert np.array_equal(_physics(env), physics)
            assert ep.success == success
        # The rollouts differ from each other (the check is not vacuous).
        assert not np.array_equal(first[0][0][-1], first[1][0][-1])
        assert env.metaworld_env.curr_path_length == 60 * env.steps_per_frame


def test_restore_matches_an_uninterrupted_episode() -> None:
    actions = np.random.default_rng(5).uniform(-1, 1, size=(60, 4))  # float64
    with MetaWorldTaskEnv("push_cup_away") as env:
        env.reset(0)
        straight = env.run(actions, render=[30, 60])
        env.reset(0)
        for a in actions[:30]:
            env.step(a)
        saved = env.save_state()
        for a in np.zeros((10, 4)):
            env.step(a)  # wander off
        env.restore_state(saved)
        resumed = env.run(actions[30:], render=[30, 60])
    assert straight.frames is not None and resumed.frames is not None
    assert np.array_equal(straight.frames, resumed.frames)
    assert straight.result == resumed.result
