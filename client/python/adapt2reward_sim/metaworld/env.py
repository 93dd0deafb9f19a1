"""A MetaWorld 3 environment wrapper for the paper's tasks: frames, variants, save/restore.

- One *frame* is ``steps_per_frame`` (default 5) MetaWorld steps with the same 4-D action
  (xyz hand-target delta, gripper effort; each in [-1, 1]). MetaWorld moves the hand target by
  at most 1 cm per step, so a frame moves it by up to 5 cm: DVD's tabletop (60-frame episodes)
  used one step of 5 cm (action scale 1/20) per frame; five 1 cm steps give the same reach with
  the arm tracking its target smoothly. An episode is ``frames_per_episode`` (60) frames; its
  video has 61 images, the initial one and one after each frame's action (as DVD's gifs).
- ``reset(seed)`` is deterministic per (task, variant, scene_seed, seed): the seed jitters the
  object's position and the hand's start by up to ``jitter`` metres (x and y).
- Rendering (180 x 120 RGB uint8 by default) uses its own ``mujoco.Renderer`` and a free camera
  (``variants.CameraSpec``), with MetaWorld's expensive visual settings off (no MSAA offscreen
  samples, no shadows, no reflections), set before the first render. Nothing is rendered unless
  ``render()`` is called. Site markers (goals, fingertip sites) are hidden.
- ``save_state()``/``restore_state()`` use ``mj_getState/mj_setState(mjSTATE_INTEGRATION)`` +
  ``mj_forward`` and the wrapper's and MetaWorld's own counters (``curr_path_length``,
  ``_prev_obs``), so rolling candidates out from a saved state reproduces them exactly.

Headless rendering: set ``MUJOCO_GL`` (``egl`` by default here; ``osmesa`` also works) before
``mujoco`` is first imported; ``adapt2reward_sim.metaworld`` sets ``MUJOCO_GL=egl`` when unset.
MetaWorld issue 448 reports corrupted renders with several envs rendering in one process; this
wrapper owns one ``mujoco.Renderer`` per env (closed by ``close()``) and the tests check frames
are reproducible across envs created in one process.
"""

from __future__ import annotations

import atexit
import contextlib
import math
import os
import pickle
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import numpy.typing as npt

from adapt2reward_sim.metaworld.appearance import Lighting
from adapt2reward_sim.metaworld.batch_rollout import BatchRollout
from adapt2reward_sim.metaworld.tasks import (
    CUP_HALF_HEIGHT,
    CUP_RADIUS,
    CUP_SCALE,
    CriterionResult,
    EpisodeTrack,
    ExpertView,
    Measures,
    SceneKind,
    TaskSpec,
    get_task,
)
from adapt2reward_sim.metaworld.variants import (
    CameraSpec,
    ColourScheme,
    SceneVariant,
    VariantName,
    make_variant,
)

FloatArray = npt.NDArray[np.float64]
Frame = npt.NDArray[np.uint8]

DEFAULT_WIDTH = 180
DEFAULT_HEIGHT = 120
DEFAULT_STEPS_PER_FRAME = 5
DEFAULT_FRAMES_PER_EPISODE = 60
DEFAULT_JITTER = 0.02


# --------------------------------------------------------------------------------------------
# Model construction: MetaWorld's XML, edited with MjSpec before it is compiled
# --------------------------------------------------------------------------------------------


def _metaworld_assets() -> Path:
    import metaworld

    return Path(metaworld.__file__).resolve().parent / "assets"


def _quat_about_x(angle: float) -> list[float]:
    return [math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]


def _edit_cup_scene(spec: mujoco.MjSpec) -> None:
    """Replace push-v3's 4 cm puck by MetaWorld's coffee mug (same body, joint and names).

    The collision geom keeps the name ``objGeom`` (MetaWorld's code refers to it) and becomes
    the mug's collision cylinder (MetaWorld's ``mug.xml``: radius 0.028, half height 0.033,
    both times ``CUP_SCALE``), hidden from rendering (group 3); the mug and its handle are
    visual-only meshes. Mass and inertia stay push-v3's.
    """
    meshes = _metaworld_assets() / "objects" / "meshes" / "coffeemachine"
    scale = [CUP_SCALE] * 3
    spec.add_mesh(name="a2r_mug", file=str(meshes / "mug.stl"), scale=scale)
    spec.add_mesh(name="a2r_mug_handle", file=str(meshes / "handle.stl"), scale=scale)
    spec.add_material(name="a2r_cup", rgba=[0.85, 0.85, 0.85, 1.0], specular=0.5, shininess=0.5)
    body = spec.body("obj")
    body.pos = [body.pos[0], body.pos[1], CUP_HALF_HEIGHT]
    geom = spec.geom("objGeom")
    geom.size = [CUP_RADIUS, CUP_HALF_HEIGHT, 0.0]
    geom.group = 3
    for mesh, pos, quat in (
        ("a2r_mug", [0.0, 0.0, -0.001 * CUP_SCALE], [1.0, 0.0, 0.0, 0.0]),
        ("a2r_mug_handle", [0.039 * CUP_SCALE, 0.0, 0.012 * CUP_SCALE], _quat_about_x(1.571)),
    ):
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh,
            material="a2r_cup",
            pos=pos,
            quat=quat,
            contype=0,
            conaffinity=0,
            group=1,
            density=0.0,
        )


@cache
def _env_class(env_name: str, scene: SceneKind) -> tuple[type, type]:
    """(MetaWorld's class, our subclass that builds the edited model)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    base = ALL_V3_ENVIRONMENTS[env_name]

    def _initialize_simulation(self: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
        spec = mujoco.MjSpec.from_file(self.fullpath)
        if scene == "cup":
            _edit_cup_scene(spec)
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    sub = type(f"A2R{base.__name__}", (base,), {"_initialize_simulation": _initialize_simulation})
    return base, sub


def apply_fast_render_settings(model: mujoco.MjModel) -> None:
    """simulators.md's settings (5 → 50-100 fps at 180x120 on CPU); call before rendering."""
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


# --------------------------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------------------------


def _root_name(model: mujoco.MjModel, body: int) -> str:
    return model.body(int(model.body_rootid[body])).name


def apply_colours(model: mujoco.MjModel, colours: ColourScheme) -> None:
    """Recolour the scene's parts in place (see ``ColourScheme``)."""
    hand = model.body("hand").id
    robot_root = int(model.body_rootid[hand])
    mats_done: set[int] = set()
    obj_slot = 0
    visible = (model.geom_group <= 2) & (model.geom_rgba[:, 3] > 0)

    def set_mat_rgb(mat: int, rgb: tuple[float, float, float]) -> None:
        model.mat_rgba[mat, :3] = rgb
        mats_done.add(mat)

    for g in range(model.ngeom):
        if not visible[g]:
            continue
        body = int(model.geom_bodyid[g])
        root = int(model.body_rootid[body])
        mat = int(model.geom_matid[g])
        name = model.geom(g).name
        if body == 0:  # world: the floor
            if name == "floor" and colours.floor is not None and mat >= 0:
                set_mat_rgb(mat, colours.floor)
            continue
        root_name = _root_name(model, body)
        if root == robot_root:
            rgba = model.geom_rgba[g]
            if mat >= 0:
                continue
            if rgba[0] > rgba[1] + 0.2 and rgba[0] > rgba[2] + 0.2:  # MetaWorld's red links
                if colours.arm is not None:
                    model.geom_rgba[g, :3] = colours.arm
            elif colours.arm_secondary is not None:
                lum = float(0.3 + 0.7 * np.mean(rgba[:3]))
                model.geom_rgba[g, :3] = np.asarray(colours.arm_secondary) * lum
            continue
        if root_name == "tablelink":
            if colours.table is not None and mat >= 0:
                set_mat_rgb(mat, colours.table)
            continue
        if root_name == "RetainingWall":
            if colours.walls is not None and mat >= 0:
                set_mat_rgb(mat, colours.walls)
            continue
        if root_name == "mocap" or not colours.objects:
            continue
        rgb = colours.objects[obj_slot % len(colours.objects)]
        if mat >= 0:
            if mat in mats_done:
                continue
            set_mat_rgb(mat, rgb)
        else:
            model.geom_rgba[g, :3] = rgb
        obj_slot += 1


@dataclass(frozen=True)
class _Look:
    """The model's original colours and lights, so scenes can be switched and undone."""

    mat_rgba: FloatArray
    geom_rgba: FloatArray
    light_diffuse: FloatArray
    headlight_ambient: FloatArray
    headlight_diffuse: FloatArray

    @staticmethod
    def of(model: mujoco.MjModel) -> _Look:
        return _Look(
            model.mat_rgba.copy(),
            model.geom_rgba.copy(),
            model.light_diffuse.copy(),
            np.array(model.vis.headlight.ambient),
            np.array(model.vis.headlight.diffuse),
        )

    def restore(self, model: mujoco.MjModel) -> None:
        model.mat_rgba[:] = self.mat_rgba
        model.geom_rgba[:] = self.geom_rgba
        model.light_diffuse[:] = self.light_diffuse
        model.vis.headlight.ambient[:] = self.headlight_ambient
        model.vis.headlight.diffuse[:] = self.headlight_diffuse


def apply_lighting(model: mujoco.MjModel, lighting: Lighting) -> None:
    """Change the scene's lights in place (see ``appearance.Lighting``)."""
    if lighting.is_default():
        return
    gain = lighting.scale * np.asarray(lighting.tint, dtype=np.float64)
    model.light_diffuse[:] = np.clip(model.light_diffuse * gain, 0.0, 1.0)
    if lighting.headlight is not None:
        h = lighting.headlight * np.asarray(lighting.tint, dtype=np.float64)
        model.vis.headlight.ambient[:] = h
        model.vis.headlight.diffuse[:] = h


# --------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimState:
    """Everything ``restore_state`` needs to continue an episode exactly."""

    physics: FloatArray
    curr_path_length: int
    prev_obs: FloatArray
    frame: int
    track: EpisodeTrack
    seed: int
    start: Measures
    cup_start: FloatArray | None


@dataclass(frozen=True)
class Episode:
    """A finished episode."""

    frames: Frame | None
    """(n, H, W, 3) uint8: the rendered images (``None`` if nothing was rendered)."""
    frame_indices: tuple[int, ...]
    """Which frames ``frames`` holds (0 = initial state, i = after the i-th action)."""
    actions: npt.NDArray[np.float32]
    """(60, 4) the actions taken."""
    success: bool
    result: CriterionResult
    success_at: tuple[bool, ...] = ()
    """The criterion's verdict at each frame of ``frame_indices`` (where a success or an undo
    happens late shows here)."""


_LIVE_ENVS: weakref.WeakSet[MetaWorldTaskEnv] = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_renderers() -> None:
    # Free the GL contexts of envs that were never closed, before mujoco's own exit handler
    # terminates EGL (it is registered when the first context is made, so registering this one
    # after that makes it run first); otherwise Renderer.__del__ reports EGL errors at exit.
    for env in list(_LIVE_ENVS):
        env._close_renderer()


def make_camera(spec: CameraSpec) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = spec.lookat
    cam.distance = spec.distance
    cam.azimuth = spec.azimuth
    cam.elevation = spec.elevation
    return cam


class MetaWorldTaskEnv:
    """One of the paper's tasks in one scene variant (see the module docstring)."""

    action_dim: int = 4
    """Actions are (dx, dy, dz, gripper), each in [-1, 1]."""

    def __init__(
        self,
        task: str | TaskSpec,
        variant: VariantName | str | SceneVariant = "train",
        *,
        scene_seed: int = 0,
        width: int = DEFAULT_WIDTH,
        height: int = DEFAULT_HEIGHT,
        steps_per_frame: int = DEFAULT_STEPS_PER_FRAME,
        frames_per_episode: int = DEFAULT_FRAMES_PER_EPISODE,
        jitter: float = DEFAULT_JITTER,
        rollout_threads: int = 1,
        batch_rollout: bool = True,
    ) -> None:
        self.task = get_task(task)
        self.variant = (
            variant if isinstance(variant, SceneVariant) else make_variant(variant, scene_seed)
        )
        self.width = width
        self.height = height
        self.steps_per_frame = steps_per_frame
        self.frames_per_episode = frames_per_episode
        self.jitter = jitter

        self._base_cls, cls = _env_class(self.task.env_name, self.task.scene)
        self._env: Any = cls(render_mode=None, width=width, height=height)
        self._env.max_path_length = 10**9  # episodes are bounded here, in frames
        self.model: mujoco.MjModel = self._env.model
        self.data: mujoco.MjData = self._env.data
        apply_fast_render_settings(self.model)
        self._original_look = _Look.of(self.model)
        self._lighting = Lighting()
        apply_colours(self.model, self.variant.colours)

        m = self.model
        self._drawer_adr = self._joint_qpos("goal_slidey") if self.task.scene == "drawer" else -1
        self._faucet_adr = self._joint_qpos("knob_Joint_1") if self.task.scene == "faucet" else -1
        self._cup_body = m.body("obj").id if self.task.scene == "cup" else -1
        self._cup_geom = m.geom("objGeom").id if self.task.scene == "cup" else -1
        self._cup_adr = self._joint_qpos("objjoint") if self.task.scene == "cup" else -1
        robot_root = int(m.body_rootid[m.body("hand").id])
        self._robot_geom_mask = m.body_rootid[m.geom_bodyid] == robot_root
        hand_subtree = self._subtree(m.body("right_hand").id)
        self._gripper_geoms = [
            g
            for g in range(m.ngeom)
            if int(m.geom_bodyid[g]) in hand_subtree
            and (m.geom_contype[g] != 0 or m.geom_conaffinity[g] != 0)
        ]

        roots = m.body_rootid[m.geom_bodyid]
        scenery = {robot_root, 0}
        for name in ("tablelink", "RetainingWall", "mocap"):
            with contextlib.suppress(KeyError):
                scenery.add(int(m.body_rootid[m.body(name).id]))
        self._object_geom_mask = np.array([int(r) not in scenery for r in roots], dtype=bool)
        self._renderer: mujoco.Renderer | None = None
        self._seg_renderer: mujoco.Renderer | None = None
        self._camera = make_camera(self.variant.camera)
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0
        self._state_size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)

        self._frame = 0
        self._seed: int | None = None
        self._start: Measures | None = None
        self._cup_start: FloatArray | None = None
        self._track = EpisodeTrack()
        self.rollout_threads = rollout_threads
        """Threads of :meth:`rollout_batch`'s C rollout."""
        self.batch_rollout = batch_rollout
        """Whether planners may use :meth:`rollout_batch` (False: always one ``step`` at a
        time, e.g. to compare the two)."""
        self._batch: BatchRollout | None = None

    # ---------------------------------------------------------------- scene

    def set_scene(self, variant: SceneVariant, lighting: Lighting | None = None) -> None:
        """Switch to another scene (camera, colours, object arrangement, lighting) without
        rebuilding the simulation; takes effect at the next ``reset``/``render``."""
        self._original_look.restore(self.model)
        self.variant = variant
        apply_colours(self.model, variant.colours)
        self._lighting = lighting or Lighting()
        apply_lighting(self.model, self._lighting)
        self._camera = make_camera(variant.camera)

    def set_task(self, task: TaskSpec) -> None:
        """Swap in a task of the same simulated scene (e.g. ``appearance.oriented_task``: the
        same cup task with its directions on another camera's axes)."""
        if task.env_name != self.task.env_name or task.scene != self.task.scene:
            raise ValueError(f"task {task.key!r} needs another scene than {self.task.key!r}")
        self.task = task

    def object_pixels(self) -> int:
        """How many pixels of the current view show the task objects (not the robot, the
        table, the walls or the floor), from MuJoCo's segmentation rendering: the simulator's
        own answer to "is the object visible from this camera"."""
        if self._seg_renderer is None:
            self._seg_renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self._seg_renderer.enable_segmentation_rendering()
            self._register_renderer()
        self._seg_renderer.update_scene(
            self.data, camera=self._camera, scene_option=self._scene_option
        )
        seg = self._seg_renderer.render()
        ids, types = seg[..., 0], seg[..., 1]
        geoms = ids[(types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)]
        if geoms.size == 0:
            return 0
        return int(self._object_geom_mask[geoms].sum())

    # ---------------------------------------------------------------- helpers

    def _joint_qpos(self, name: str) -> int:
        return int(self.model.jnt_qposadr[self.model.joint(name).id])

    def _subtree(self, root: int) -> set[int]:
        m = self.model
        out = {root}
        for b in range(root + 1, m.nbody):
            if int(m.body_parentid[b]) in out:
                out.add(b)
        return out

    @property
    def metaworld_env(self) -> Any:
        """The underlying MetaWorld environment (an instance of a subclass of its class)."""
        return self._env

    @property
    def frame(self) -> int:
        """Frames taken in this episode (0 after ``reset``)."""
        return self._frame

    @property
    def done(self) -> bool:
        return self._frame >= self.frames_per_episode

    @property
    def metres_per_action(self) -> float:
        return float(self.steps_per_frame * self._env.action_scale)

    # ---------------------------------------------------------------- reset

    def _rand_vec(self, obj_xy: FloatArray) -> FloatArray:
        x, y = float(obj_xy[0]), float(obj_xy[1])
        if self.task.scene == "cup":
            # push-v3 needs its goal >= 0.15 from the object (it loops otherwise); unused here.
            return np.array([x, y, CUP_HALF_HEIGHT, x, y + 0.2, CUP_HALF_HEIGHT])
        return np.array([x, y, 0.0])

    def reset(self, seed: int) -> None:
        """Start an episode; deterministic per (task, variant, scene_seed, seed)."""
        from metaworld.types import Task

        rng = np.random.default_rng([int(seed), 0xA2E])
        obj_jitter = rng.uniform(-self.jitter, self.jitter, size=2)
        hand_jitter = rng.uniform(-self.jitter, self.jitter, size=2)
        obj_xy = (
            np.asarray(self.task.object_xy)
            + np.asarray(self.variant.arrangement.shift_xy)
            + obj_jitter
        )
        hx, hy, hz = self.task.hand_start
        env = self._env
        env.hand_init_pos = np.array([hx + hand_jitter[0], hy + hand_jitter[1], hz])
        data = {
            "env_cls": self._base_cls,
            "rand_vec": self._rand_vec(obj_xy),
            "partially_observable": True,
        }
        env.set_task(Task(env_name=self.task.env_name, data=pickle.dumps(data)))
        env.reset()
        m, d = self.model, self.data
        if self.task.scene == "drawer":
            d.qpos[self._drawer_adr] = -self.task.drawer_opening
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            env.obj_init_pos = env._get_pos_objects().copy()
        mujoco.mj_forward(m, d)
        env._prev_obs = env._get_curr_obs_combined_no_goal()
        self._seed = int(seed)
        self._frame = 0
        self._track = EpisodeTrack()
        self._start = self.measures()
        self._cup_start = None if self._start.cup_pos is None else self._start.cup_pos.copy()
        self._update_frame_track(self._start)

    # ---------------------------------------------------------------- stepping

    def touching_cup(self) -> bool:
        """Whether a robot geom touches the cup in the current contacts."""
        d = self.data
        n = d.ncon
        if n == 0:
            return False
        g1 = d.contact.geom1[:n]
        g2 = d.contact.geom2[:n]
        cup = self._cup_geom
        mask = self._robot_geom_mask
        return bool(np.any(((g1 == cup) & mask[g2]) | ((g2 == cup) & mask[g1])))

    def _update_step_track(self) -> None:
        if self._cup_adr < 0 or self._cup_start is None:
            return
        xy = self.data.qpos[self._cup_adr : self._cup_adr + 2]
        disp = float(np.hypot(xy[0] - self._cup_start[0], xy[1] - self._cup_start[1]))
        if disp > self._track.max_cup_displacement:
            self._track.max_cup_displacement = disp
        if not self._track.touched_cup and self.touching_cup():
            self._track.touched_cup = True

    def _update_frame_track(self, m: Measures) -> None:
        if not math.isnan(m.gripper_cup_distance):
            self._track.min_gripper_cup_distance = min(
                self._track.min_gripper_cup_distance, m.gripper_cup_distance
            )

    def step(self, action: Sequence[float] | np.ndarray) -> None:
        """Take one frame: ``steps_per_frame`` MetaWorld steps with ``action``.

        The action is rounded to float32 (MetaWorld's action dtype) and clipped to [-1, 1], so
        a float64 action and its float32 copy (as ``Episode.actions`` stores it) give the same
        rollout.
        """
        if self._start is None:
            raise RuntimeError("call reset(seed) before step()")
        if self.done:
            raise RuntimeError(f"the episode is over ({self.frames_per_episode} frames)")
        a = np.clip(np.asarray(action, dtype=np.float32).reshape(4), -1.0, 1.0).astype(np.float64)
        env = self._env
        ctrl = [a[3], -a[3]]
        for _ in range(self.steps_per_frame):
            # MetaWorld's step() minus its reward computation (the costly part: its contact
            # scan in Python); the physics are identical.
            env.set_xyz_action(a[:3])
            env.do_simulation(ctrl, n_frames=env.frame_skip)
            env.curr_path_length += 1
            self._update_step_track()
        # Positions and everything derived from them for this frame's observations, measures
        # and render (mj_step leaves them one physics step behind). mj_forward also rewrites
        # the constraint solver's warm start; put the one the physics left back, so that the
        # frames of an episode are one uninterrupted simulation, as MetaWorld's own steps and
        # MuJoCo's C rollout of all of them at once (batch_rollout) are.
        warm = self.data.qacc_warmstart.copy()
        mujoco.mj_forward(self.model, self.data)
        self.data.qacc_warmstart[:] = warm
        env._prev_obs = env._get_curr_obs_combined_no_goal()
        self._frame += 1
        self._update_frame_track(self.measures())

    @property
    def tracks_every_step(self) -> bool:
        """Whether the task's criterion reads quantities accumulated after every MetaWorld
        step (the cup tasks), not only the start and end state."""
        return self._cup_adr >= 0

    @property
    def cup_qpos_address(self) -> int:
        """Where the cup's free joint starts in ``qpos`` (-1 without a cup)."""
        return self._cup_adr

    def can_rollout_batch(self) -> bool:
        """Whether planners should use :meth:`rollout_batch` (``batch_rollout``)."""
        return self.batch_rollout

    def rollout_batch(
        self,
        state: SimState,
        actions: npt.NDArray[np.float64],
        frame_ids: Sequence[int],
        timing: Any = None,
    ) -> list[tuple[Frame, float, bool]]:
        """Candidates ``actions`` (G, frames, steps, 4) rolled out from ``state`` in MuJoCo's C
        rollout (``batch_rollout``): each candidate's frames ``frame_ids``, oracle score and
        success, as ``vmpc.rollout`` gives them one at a time."""
        if self._batch is None:
            self._batch = BatchRollout(self, self.rollout_threads)
        return self._batch.run(state, actions, frame_ids, timing)

    # ---------------------------------------------------------------- state

    def measures(self) -> Measures:
        """Task quantities now (see ``tasks.Measures``)."""
        env, d = self._env, self.data
        kwargs: dict[str, Any] = {}
        if self._drawer_adr >= 0:
            kwargs["drawer_opening"] = float(-d.qpos[self._drawer_adr])
        if self._faucet_adr >= 0:
            kwargs["faucet_angle"] = float(d.qpos[self._faucet_adr])
        if self._cup_body >= 0:
            kwargs["cup_pos"] = d.xpos[self._cup_body].copy()
            kwargs["cup_upright"] = float(d.xmat[self._cup_body][8])
            kwargs["gripper_cup_distance"] = self.gripper_cup_distance()
        return Measures(
            tcp=np.array(env.tcp_center, dtype=np.float64),
            hand=d.body("hand").xpos.copy(),
            obj=np.array(env._get_pos_objects(), dtype=np.float64),
            **kwargs,
        )

    def gripper_cup_distance(self, distmax: float = 0.2) -> float:
        """Smallest distance between the gripper's collision geoms and the cup now."""
        m, d = self.model, self.data
        best = distmax
        for g in self._gripper_geoms:
            dist = mujoco.mj_geomDistance(m, d, g, self._cup_geom, distmax, None)
            best = min(best, dist)
        return max(float(best), 0.0)

    @property
    def start_measures(self) -> Measures:
        if self._start is None:
            raise RuntimeError("call reset(seed) first")
        return self._start

    @property
    def track(self) -> EpisodeTrack:
        return self._track.copy()

    def evaluate(self) -> CriterionResult:
        """The task criterion on the current state (meant for the end of the episode)."""
        return self.task.criterion.evaluate(self.start_measures, self.measures(), self._track)

    def success(self) -> bool:
        return self.evaluate().success

    def oracle_score(self) -> float:
        """The criterion's graded progress on the current state (``Criterion.score``): the
        ground-truth reward for an oracle planner."""
        return self.task.criterion.score(self.start_measures, self.measures(), self._track)

    def save_state(self) -> SimState:
        """The episode's full state (physics, counters, tracked quantities, its reset seed)."""
        if self._start is None or self._seed is None:
            raise RuntimeError("call reset(seed) first")
        buf = np.empty(self._state_size, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, buf, mujoco.mjtState.mjSTATE_INTEGRATION)
        return SimState(
            physics=buf,
            curr_path_length=int(self._env.curr_path_length),
            prev_obs=np.array(self._env._prev_obs, copy=True),
            frame=self._frame,
            track=self._track.copy(),
            seed=self._seed,
            start=self._start,
            cup_start=None if self._cup_start is None else self._cup_start.copy(),
        )

    def restore_state(self, state: SimState) -> None:
        """Return to a state saved by ``save_state`` of this env.

        A state from another episode (another reset seed) first resets with its seed, since a
        reset also moves model bodies (the drawer, the faucet) that the physics state omits.
        """
        if state.seed != self._seed:
            self.reset(state.seed)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(self.model, self.data, state.physics, spec)
        mujoco.mj_forward(self.model, self.data)
        # mj_forward rewrites qacc_warmstart (the constraint solver's starting point) with a
        # result that differs from the saved one in the last bits; set the state once more so
        # that the next step starts from exactly the saved warm start (replays then match the
        # uninterrupted episode bit for bit, not just to 1e-12).
        mujoco.mj_setState(self.model, self.data, state.physics, spec)
        self._env.curr_path_length = state.curr_path_length
        self._env._prev_obs = state.prev_obs.copy()
        self._frame = state.frame
        self._track = state.track.copy()
        self._start = state.start
        self._cup_start = None if state.cup_start is None else state.cup_start.copy()

    # ---------------------------------------------------------------- rendering

    def render(self) -> Frame:
        """The current view: (height, width, 3) uint8, upright."""
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            except mujoco.FatalError as e:
                raise RuntimeError(
                    f"cannot create an OpenGL context ({e}); for headless rendering set "
                    "MUJOCO_GL=egl (or osmesa) before mujoco is first imported (importing "
                    "adapt2reward_sim.metaworld first does it), and see docs/metaworld.md for "
                    "the system libraries"
                ) from e
            self._register_renderer()
        self._renderer.update_scene(self.data, camera=self._camera, scene_option=self._scene_option)
        return self._renderer.render()

    def _register_renderer(self) -> None:
        """Have this env's GL contexts freed before MuJoCo's own exit handler runs."""
        global _ATEXIT_REGISTERED
        if not _ATEXIT_REGISTERED:
            atexit.register(_close_renderers)
            _ATEXIT_REGISTERED = True
        _LIVE_ENVS.add(self)

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._seg_renderer is not None:
            self._seg_renderer.close()
            self._seg_renderer = None
        _LIVE_ENVS.discard(self)

    def close(self) -> None:
        """Free the renderer's GL context (the env stays usable; a later render makes a new
        one)."""
        self._close_renderer()
        if self._batch is not None:
            self._batch.close()
            self._batch = None
        self._env.close()

    def __enter__(self) -> MetaWorldTaskEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- episodes

    def expert_action(self) -> np.ndarray:
        """The task's scripted expert's action for the current frame."""
        view = ExpertView(
            measures=self.measures(),
            cup_start=self._cup_start,
            track=self._track.copy(),
            metres_per_action=self.metres_per_action,
        )
        return np.asarray(self.task.expert(view), dtype=np.float32)

    def run(
        self,
        policy: Callable[[MetaWorldTaskEnv], Sequence[float] | np.ndarray] | npt.ArrayLike,
        render: bool | Sequence[int] = True,
    ) -> Episode:
        """Play the rest of the episode from the current state.

        ``policy`` is a callable ``env -> action`` or an array of actions (one per remaining
        frame). ``render``: True renders every frame (including the current one), False none,
        or a sequence of frame indices to render.
        """
        if callable(policy):
            act: Callable[[int], np.ndarray] = lambda i: np.asarray(policy(self))  # noqa: E731
        else:
            arr = np.asarray(policy, dtype=np.float32)
            first = self._frame
            remaining = self.frames_per_episode - first
            if arr.shape != (remaining, 4):
                raise ValueError(f"expected ({remaining}, 4) actions, got {arr.shape}")
            act = lambda i: arr[i - first]  # noqa: E731
        if render is True:
            wanted: set[int] = set(range(self._frame, self.frames_per_episode + 1))
        elif render is False:
            wanted = set()
        else:
            wanted = {int(i) for i in render}
        frames: list[Frame] = []
        indices: list[int] = []
        success_at: list[bool] = []
        actions: list[np.ndarray] = []
        if self._frame in wanted:
            frames.append(self.render())
            indices.append(self._frame)
            success_at.append(self.evaluate().success)
        while not self.done:
            a = np.clip(np.asarray(act(self._frame), dtype=np.float32).reshape(4), -1, 1)
            actions.append(a)
            self.step(a)
            if self._frame in wanted:
                frames.append(self.render())
                indices.append(self._frame)
                success_at.append(self.evaluate().success)
        result = self.evaluate()
        return Episode(
            frames=np.stack(frames) if frames else None,
            frame_indices=tuple(indices),
            actions=np.stack(actions) if actions else np.zeros((0, 4), np.float32),
            success=result.success,
            result=result,
            success_at=tuple(success_at),
        )

    def run_expert(
        self,
        seed: int,
        render: bool | Sequence[int] = True,
        noise: float = 0.0,
        noise_seed: int | None = None,
    ) -> Episode:
        """Reset with ``seed`` and run the scripted expert, with optional uniform action noise
        in [-noise, noise] (the paper's data collection uses 0.03)."""
        self.reset(seed)
        rng = np.random.default_rng(seed if noise_seed is None else noise_seed)

        def policy(env: MetaWorldTaskEnv) -> np.ndarray:
            a = env.expert_action()
            if noise > 0:
                a = a + rng.uniform(-noise, noise, size=4).astype(np.float32)
            return a

        return self.run(policy, render=render)
