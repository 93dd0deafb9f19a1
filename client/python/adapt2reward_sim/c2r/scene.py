"""The Concept2Robot-style tabletop scene in PyBullet: a table, a 7-DoF Franka Panda from
``pybullet_data`` with its own parallel gripper, objects built from primitives, and a static
camera at 160x120 (the tiny renderer).

The paper's scenes use a Robotiq 2F-85 gripper, which ``pybullet_data`` does not ship; the Panda's
own two-finger hand stands in. Grasps are made rigid with a fixed constraint when the closed
gripper is at the object (as suction or "magic" grasps in other PyBullet benchmarks do): the
learning problem is where to reach and where to go, not finger contact physics.

Frame: the table top is z = 0; the robot's base is at x = -0.55 and it faces +x; the training
camera looks at the table from the front (from +x), so the image's right is +y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pybullet_data

IMAGE_W = 160
IMAGE_H = 120
ROBOT_BASE = (-0.55, 0.0, 0.0)
EE_LINK = 11
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
REST_POSE = (0.0, -0.4, 0.0, -2.4, 0.0, 2.0, 0.785)


@dataclass(frozen=True)
class Camera:
    """A static pinhole camera: eye looking at target, vertical field of view in degrees."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov: float = 50.0

    @staticmethod
    def orbit(
        azimuth_deg: float, elevation_deg: float, distance: float, target: tuple[float, ...]
    ) -> Camera:
        """The camera at ``azimuth`` (0: on +x, looking at -x) and ``elevation`` above the
        table plane, ``distance`` from ``target``."""
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        t = (float(target[0]), float(target[1]), float(target[2]))
        eye = (
            t[0] + distance * math.cos(el) * math.cos(az),
            t[1] + distance * math.cos(el) * math.sin(az),
            t[2] + distance * math.sin(el),
        )
        return Camera(eye, t)

    def ground_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(right, away) on the table plane, unit vectors: the image's left-to-right direction
        and the direction away from the camera, as the instructions mean them."""
        f = np.array(self.target) - np.array(self.eye)
        away = f[:2] / np.linalg.norm(f[:2])
        # Right is forward x up: for forward -x, +y.
        return np.array([away[1], -away[0]]), away


TRAIN_CAMERA = Camera.orbit(0.0, 42.0, 0.62, (-0.03, 0.0, 0.0))


@dataclass(frozen=True)
class ObjectStyle:
    """What an object looks like and its size: ``size`` is the half extents of a box (x, y, z),
    or (radius, radius, half height) of a cylinder."""

    shape: str  # "box" or "cylinder"
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    mass: float = 0.2


STYLES: dict[str, ObjectStyle] = {
    "box": ObjectStyle("box", (0.025, 0.025, 0.025), (0.85, 0.15, 0.12, 1.0), 0.2),
    "box2": ObjectStyle("box", (0.025, 0.025, 0.025), (0.15, 0.35, 0.85, 1.0), 0.2),
    "book": ObjectStyle("box", (0.075, 0.055, 0.012), (0.2, 0.55, 0.25, 1.0), 0.3),
    "cup": ObjectStyle("cylinder", (0.03, 0.03, 0.04), (0.95, 0.85, 0.2, 1.0), 0.15),
}
TABLE_RGBA = (0.62, 0.48, 0.33, 1.0)


@dataclass
class Placement:
    """An object of the scene: its name in the task, style, initial pose."""

    name: str
    style: ObjectStyle
    xy: tuple[float, float]
    yaw: float = 0.0
    z: float | None = None  # None: resting on the table
    held: bool = False


@dataclass
class SceneSpec:
    """Everything that makes one episode's scene: camera, objects, distractors."""

    camera: Camera
    objects: list[Placement]
    distractors: list[Placement] = field(default_factory=list)
    table_rgba: tuple[float, float, float, float] = TABLE_RGBA


class World:
    """One PyBullet client holding the table, the robot and a scene's objects."""

    def __init__(self) -> None:
        self.cid = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        self.timestep = 1.0 / 240.0
        self.bodies: dict[str, int] = {}
        self._spec: SceneSpec | None = None
        self._build_static()

    def _build_static(self) -> None:
        c = self.cid
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(self.timestep, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=40, physicsClientId=c)
        p.loadURDF("plane.urdf", [0, 0, -0.7], physicsClientId=c)
        half = (0.45, 0.55, 0.02)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA, physicsClientId=c
        )
        self.table = p.createMultiBody(0, col, vis, [-0.2, 0, -0.02], physicsClientId=c)
        p.changeDynamics(self.table, -1, lateralFriction=0.5, physicsClientId=c)
        self.robot = p.loadURDF(
            "franka_panda/panda.urdf",
            ROBOT_BASE,
            useFixedBase=True,
            flags=p.URDF_ENABLE_CACHED_GRAPHICS_SHAPES,
            physicsClientId=c,
        )
        for j, q in zip(ARM_JOINTS, REST_POSE, strict=True):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, 0.0, physicsClientId=c)
        self.bodies = {}

    def set_scene(self, spec: SceneSpec) -> None:
        """Rebuilds the world with ``spec``'s objects. The whole simulation is reset (not just
        the objects swapped), so that an episode depends only on its scene and actions, not on
        the episodes this world ran before (the solver's warm starts and contact caches)."""
        c = self.cid
        self._build_static()
        p.changeVisualShape(self.table, -1, rgbaColor=spec.table_rgba, physicsClientId=c)
        for pl in [*spec.objects, *spec.distractors]:
            self.bodies[pl.name] = self._make_body(pl)
        self._spec = spec

    def _make_body(self, pl: Placement) -> int:
        c, st = self.cid, pl.style
        if st.shape == "box":
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=st.size, physicsClientId=c)
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=st.size, rgbaColor=st.rgba, physicsClientId=c
            )
        else:
            h = 2 * st.size[2]
            col = p.createCollisionShape(
                p.GEOM_CYLINDER, radius=st.size[0], height=h, physicsClientId=c
            )
            vis = p.createVisualShape(
                p.GEOM_CYLINDER, radius=st.size[0], length=h, rgbaColor=st.rgba, physicsClientId=c
            )
        z = st.size[2] + 0.0005 if pl.z is None else pl.z
        quat = p.getQuaternionFromEuler((0, 0, pl.yaw))
        b = p.createMultiBody(st.mass, col, vis, [pl.xy[0], pl.xy[1], z], quat, physicsClientId=c)
        # A cup's smooth base slides where a box's would grip (and a cup pushed with more
        # friction under it tips over).
        friction = 0.35 if st.shape == "cylinder" else 0.6
        p.changeDynamics(
            b,
            -1,
            lateralFriction=friction,
            spinningFriction=0.001,
            rollingFriction=0.0001,
            physicsClientId=c,
        )
        return b

    @property
    def spec(self) -> SceneSpec:
        if self._spec is None:
            raise RuntimeError("no scene set")
        return self._spec

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = p.getBasePositionAndOrientation(self.bodies[name], physicsClientId=self.cid)
        return np.array(pos), np.array(quat)

    def ee_position(self) -> np.ndarray:
        s = p.getLinkState(
            self.robot, EE_LINK, computeForwardKinematics=True, physicsClientId=self.cid
        )
        return np.array(s[4])

    def ik(self, target: np.ndarray, yaw: float = 0.0) -> list[float]:
        """Joint angles that put the grasp point at ``target``, pointing down, the fingers'
        axis turned by ``yaw`` from the world's y axis."""
        q = p.calculateInverseKinematics(
            self.robot,
            EE_LINK,
            target.tolist(),
            p.getQuaternionFromEuler((math.pi, 0.0, yaw)),
            maxNumIterations=50,
            residualThreshold=1e-4,
            physicsClientId=self.cid,
        )
        return list(q[:7])

    def reset_arm(self, ee_target: np.ndarray) -> None:
        """Puts the arm (kinematically) with its grasp point at ``ee_target``, gripper down."""
        c = self.cid
        for j, q in zip(ARM_JOINTS, REST_POSE, strict=True):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        for _ in range(4):
            q = self.ik(ee_target)
            for j, v in zip(ARM_JOINTS, q, strict=True):
                p.resetJointState(self.robot, j, v, physicsClientId=c)
        self.command_arm(ee_target)
        self.set_fingers(0.0)

    def command_arm(self, ee_target: np.ndarray, yaw: float = 0.0) -> None:
        q = self.ik(ee_target, yaw)
        p.setJointMotorControlArray(
            self.robot,
            list(ARM_JOINTS),
            p.POSITION_CONTROL,
            targetPositions=q,
            forces=[240.0] * 7,
            positionGains=[0.25] * 7,
            physicsClientId=self.cid,
        )

    def set_fingers(self, opening: float) -> None:
        for j in FINGER_JOINTS:
            p.setJointMotorControl2(
                self.robot, j, p.POSITION_CONTROL, opening, force=40.0, physicsClientId=self.cid
            )
            p.resetJointState(self.robot, j, opening, physicsClientId=self.cid)

    def step(self, n: int) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.cid)

    def render(self) -> np.ndarray:
        cam = self.spec.camera
        view = p.computeViewMatrix(cam.eye, cam.target, (0, 0, 1), physicsClientId=self.cid)
        proj = p.computeProjectionMatrixFOV(
            cam.fov, IMAGE_W / IMAGE_H, 0.05, 4.0, physicsClientId=self.cid
        )
        _, _, rgba, _, _ = p.getCameraImage(
            IMAGE_W,
            IMAGE_H,
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            shadow=0,
            physicsClientId=self.cid,
        )
        img = np.asarray(rgba, dtype=np.uint8).reshape(IMAGE_H, IMAGE_W, 4)
        return np.ascontiguousarray(img[:, :, :3])

    def close(self) -> None:
        if self.cid >= 0:
            p.disconnect(self.cid)
            self.cid = -1
