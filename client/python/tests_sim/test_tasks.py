"""Task criteria and scripted experts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from adapt2reward_sim.metaworld import SOURCE_TASKS, TARGET_TASKS, TASKS, MetaWorldTaskEnv, get_task
from adapt2reward_sim.metaworld.tasks import (
    AWAY_XY,
    RIGHT_XY,
    CupMoved,
    CupPoked,
    DrawerClosed,
    EpisodeTrack,
    Measures,
)


def _measures(cup: tuple[float, float] | None = None, drawer: float = math.nan) -> Measures:
    z = np.zeros(3)
    return Measures(
        tcp=z,
        hand=z,
        obj=z,
        drawer_opening=drawer,
        cup_pos=None if cup is None else np.array([cup[0], cup[1], 0.05]),
        cup_upright=1.0,
    )


def test_task_table_matches_the_paper() -> None:
    assert len(TASKS) == 7
    assert {get_task(k).instruction for k in TARGET_TASKS} == {
        "closing drawer",
        "moving cup away from the camera",
        "moving the handle of the faucet",
        "pushing cup from left to right",
    }
    assert {get_task(k).instruction for k in SOURCE_TASKS} == {
        "opening drawer",
        "pushing cup from right to left",
        "poking cup so lightly that it doesn't or almost doesn't move",
    }
    assert get_task("closing drawer").key == "close_drawer"
    assert get_task("close_drawer").env_name == "drawer-close-v3"
    with pytest.raises(KeyError):
        get_task("juggling")


def test_directions_are_orthonormal() -> None:
    r, a = np.array(RIGHT_XY), np.array(AWAY_XY)
    assert np.linalg.norm(r) == pytest.approx(1.0)
    assert np.linalg.norm(a) == pytest.approx(1.0)
    assert r @ a == pytest.approx(0.0, abs=1e-12)
    # Right of the viewing direction, seen from above: a clockwise turn.
    assert a[0] * r[1] - a[1] * r[0] == pytest.approx(-1.0)


def test_criteria_on_synthetic_states() -> None:
    track = EpisodeTrack()
    closed = DrawerClosed(0.05)
    assert closed.evaluate(_measures(drawer=0.07), _measures(drawer=0.049), track).success
    assert not closed.evaluate(_measures(drawer=0.07), _measures(drawer=0.051), track).success

    right = CupMoved(direction=RIGHT_XY, min_distance=0.05)
    start = (0.0, 0.66)
    moved = (start[0] + 0.06 * RIGHT_XY[0], start[1] + 0.06 * RIGHT_XY[1])
    back = (start[0] - 0.06 * RIGHT_XY[0], start[1] - 0.06 * RIGHT_XY[1])
    assert right.evaluate(_measures(start), _measures(moved), track).success
    assert not right.evaluate(_measures(start), _measures(back), track).success

    away = CupMoved(direction=AWAY_XY, min_distance=0.1, max_lateral=0.05)
    far = (start[0] + 0.12 * AWAY_XY[0], start[1] + 0.12 * AWAY_XY[1])
    assert away.evaluate(_measures(start), _measures(far), track).success
    skew = (far[0] + 0.06 * RIGHT_XY[0], far[1] + 0.06 * RIGHT_XY[1])
    assert not away.evaluate(_measures(start), _measures(skew), track).success

    poke = CupPoked(max_displacement=0.02, touch_distance=0.01)
    touched = EpisodeTrack(touched_cup=True, max_cup_displacement=0.005)
    assert poke.evaluate(_measures(start), _measures(start), touched).success
    assert not poke.evaluate(_measures(start), _measures(start), EpisodeTrack()).success
    shoved = EpisodeTrack(touched_cup=True, max_cup_displacement=0.04)
    assert not poke.evaluate(_measures(start), _measures(start), shoved).success
    near = EpisodeTrack(min_gripper_cup_distance=0.005)
    assert poke.evaluate(_measures(start), _measures(start), near).success


def test_cup_oracle_score_puts_every_success_above_every_failure() -> None:
    # The oracle planner maximises the score: a cup thrown far and toppled, or pushed far
    # sideways, must not outscore a modest clean push (it did before: distance minus a small
    # toppling penalty picked thrown cups over successes).
    away = CupMoved(direction=AWAY_XY, min_distance=0.1, max_lateral=0.05)
    start = (0.0, 0.0)
    u = np.asarray(AWAY_XY)

    def at(dist: float, upright: float = 1.0) -> Measures:
        m = _measures((float(u[0] * dist), float(u[1] * dist)))
        return dataclasses.replace(m, cup_upright=upright)

    track = EpisodeTrack(touched_cup=True)
    clean = away.score(_measures(start), at(0.11), track)
    thrown = away.score(_measures(start), at(0.6, upright=0.2), track)
    short = away.score(_measures(start), at(0.05), track)
    far_clean = away.score(_measures(start), at(0.6), track)
    assert away.evaluate(_measures(start), at(0.11), track).success
    assert not away.evaluate(_measures(start), at(0.6, upright=0.2), track).success
    assert clean > short > thrown
    assert thrown <= 0.0
    # Progress saturates at twice the distance: further is no better, and still a success.
    assert far_clean == pytest.approx(away.score(_measures(start), at(0.2), track))
    assert far_clean > clean


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_and_doing_nothing_fails(task: str) -> None:
    with MetaWorldTaskEnv(task, "train") as env:
        for seed in (0, 1, 2):
            ep = env.run_expert(seed, render=False)
            assert ep.success, (seed, ep.result.values)
            assert ep.actions.shape == (60, 4)
            expert_score = env.oracle_score()
            env.reset(seed)
            idle = env.run(np.zeros((60, 4)), render=False)
            assert not idle.success, (seed, idle.result.values)
            assert env.oracle_score() < expert_score
        noisy = env.run_expert(3, render=False, noise=0.03)
        assert noisy.success, noisy.result.values
    with MetaWorldTaskEnv(task, "test3") as env:
        ep = env.run_expert(0, render=False)
        assert ep.success, ep.result.values
        env.reset(0)
        assert not env.run(np.zeros((60, 4)), render=False).success


def test_episode_length_and_counters() -> None:
    with MetaWorldTaskEnv("close_drawer") as env:
        env.reset(0)
        assert env.frame == 0 and not env.done
        for _ in range(60):
            env.step(np.zeros(4))
        assert env.done and env.frame == 60
        assert env.metaworld_env.curr_path_length == 60 * env.steps_per_frame
        with pytest.raises(RuntimeError):
            env.step(np.zeros(4))
