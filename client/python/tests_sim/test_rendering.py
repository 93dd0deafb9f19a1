"""Frames: shape, orientation (checked against an independent pinhole projection), variants,
determinism."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from adapt2reward_sim.metaworld import VARIANTS, MetaWorldTaskEnv, make_variant
from adapt2reward_sim.metaworld.tasks import AWAY_XY, CUP_HALF_HEIGHT, CUP_XY, RIGHT_XY
from adapt2reward_sim.metaworld.variants import TRAIN_CAMERA, CameraSpec


def _project(p: np.ndarray, cam: CameraSpec, width: int, height: int, fovy: float) -> np.ndarray:
    """(column, row) of world point ``p`` for MuJoCo's free camera, computed from scratch."""
    az, el = math.radians(cam.azimuth), math.radians(cam.elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    right = np.cross(forward, up)
    eye = np.asarray(cam.lookat) - cam.distance * forward
    v = p - eye
    f = (height / 2) / math.tan(math.radians(fovy) / 2)
    depth = v @ forward
    return np.array([width / 2 + f * (v @ right) / depth, height / 2 - f * (v @ up) / depth])


def _place_cup(env: MetaWorldTaskEnv, xyz: tuple[float, float, float]) -> None:
    adr = int(env.model.jnt_qposadr[env.model.joint("objjoint").id])
    env.data.qpos[adr : adr + 3] = xyz
    env.data.qpos[adr + 3 : adr + 7] = [1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(env.model, env.data)


def _cup_centroid(env: MetaWorldTaskEnv, xyz: tuple[float, float, float]) -> np.ndarray:
    """Centroid (column, row) of the pixels that change when the cup is placed at ``xyz``."""
    _place_cup(env, (5.0, 5.0, -3.0))  # out of sight, under the floor
    empty = env.render().astype(np.int32)
    _place_cup(env, xyz)
    with_cup = env.render().astype(np.int32)
    mask = np.abs(with_cup - empty).max(axis=2) > 30
    assert mask.sum() > 20, "the cup is not visible"
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


def test_frames_shape_dtype_and_count() -> None:
    with MetaWorldTaskEnv("close_drawer") as env:
        ep = env.run_expert(0, render=True)
        assert ep.frames is not None
        assert ep.frames.shape == (61, 120, 180, 3)
        assert ep.frames.dtype == np.uint8
        assert ep.frame_indices == tuple(range(61))
        assert not np.array_equal(ep.frames[0], ep.frames[-1])
        # The fast settings from simulators.md are in place before the first render.
        assert env.model.vis.quality.offsamples == 0
        assert not env.model.light_castshadow.any()
        assert not env.model.mat_reflectance.any()
        env.reset(0)
        ends = env.run(np.zeros((60, 4)), render=[0, 60])
        assert ends.frame_indices == (0, 60)
        assert ends.frames is not None and ends.frames.shape == (2, 120, 180, 3)


@pytest.mark.parametrize("variant", ["train", "test2"])
def test_frames_are_upright_and_not_mirrored(variant: str) -> None:
    """The cup shows up where an independent projection of its centre says it should: a
    vertically flipped or mirrored frame fails, as does a wrong camera."""
    with MetaWorldTaskEnv("poke_cup", variant) as env:
        env.reset(0)
        cam = env.variant.camera
        fovy = float(env.model.vis.global_.fovy)
        r, a = np.array(RIGHT_XY), np.array(AWAY_XY)
        c = np.array(CUP_XY)
        z = CUP_HALF_HEIGHT
        points = {
            "centre": (*c, z),
            "right": (*(c + 0.12 * r), z),
            "left": (*(c - 0.12 * r), z),
            "away": (*(c + 0.12 * a), z),
            "near": (*(c - 0.12 * a), z),
            "raised": (*c, z + 0.12),
        }
        seen = {k: _cup_centroid(env, p) for k, p in points.items()}
        for k, p in points.items():
            expected = _project(np.asarray(p), cam, env.width, env.height, fovy)
            assert np.linalg.norm(seen[k] - expected) < 4.0, (k, seen[k], expected)
        # Image axes: right is right, farther is higher up, raised is higher up.
        assert seen["right"][0] > seen["centre"][0] + 5 > seen["left"][0] + 10
        assert seen["away"][1] < seen["centre"][1] - 3
        assert seen["near"][1] > seen["centre"][1] + 3
        assert seen["raised"][1] < seen["centre"][1] - 5


@pytest.mark.parametrize("task", ["close_drawer", "move_faucet_handle", "push_cup_left_to_right"])
def test_table_fills_the_bottom_of_the_frame(task: str) -> None:
    """Upright, the training scene's wooden table top (brown: red > green > blue, unlike the
    red arm and the grey walls and background) fills the bottom rows, not the top rows."""
    with MetaWorldTaskEnv(task) as env:
        env.reset(0)
        f = env.render().astype(np.int32)
    wood = (f[:, :, 1] > f[:, :, 2] + 5) & (f[:, :, 0] > f[:, :, 1] + 10)
    assert wood[-40:].mean() > 0.5
    assert wood[:20].mean() < 0.1


def test_variants_differ_from_train() -> None:
    frames: dict[str, np.ndarray] = {}
    objects: dict[str, np.ndarray] = {}
    for variant in VARIANTS:
        with MetaWorldTaskEnv("close_drawer", variant) as env:
            env.reset(0)
            frames[variant] = env.render().astype(np.int32)
            objects[variant] = env.measures().obj
    for variant in ("test1", "test2", "test3"):
        diff = np.abs(frames[variant] - frames["train"]).mean()
        assert diff > 15, (variant, diff)
    assert np.abs(frames["test2"] - frames["test1"]).mean() > 10  # the viewpoint
    assert np.abs(frames["test3"] - frames["test2"]).mean() > 3  # the arrangement
    assert np.allclose(objects["train"], objects["test1"])
    assert np.allclose(objects["train"], objects["test2"])
    shift = np.asarray(make_variant("test3").arrangement.shift_xy)
    assert np.allclose(objects["test3"][:2] - objects["train"][:2], shift, atol=1e-6)
    assert make_variant("test1").camera == TRAIN_CAMERA
    assert make_variant("test2").camera != TRAIN_CAMERA
    assert make_variant("test2").colours == make_variant("test1").colours
    assert make_variant("test1", scene_seed=1).colours != make_variant("test1").colours


@pytest.mark.parametrize("task", ["open_drawer", "move_faucet_handle", "push_cup_away"])
def test_same_seed_same_frames(task: str) -> None:
    """Two envs, same (task, variant, seed): identical frames; another seed: other frames."""
    runs = []
    for _ in range(2):
        with MetaWorldTaskEnv(task, "test3") as env:
            runs.append(env.run_expert(5, render=[0, 10, 30, 60]))
    assert runs[0].frames is not None and runs[1].frames is not None
    assert np.array_equal(runs[0].frames, runs[1].frames)
    assert np.array_equal(runs[0].actions, runs[1].actions)
    with MetaWorldTaskEnv(task, "test3") as env:
        env.reset(6)
        other = env.render()
    assert not np.array_equal(other, runs[0].frames[0])
