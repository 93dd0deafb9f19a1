"""One Concept2Robot-style task in one scene variant: reset to a seeded scene, run one goal
action as a 49-step open-loop trajectory (one frame per step, rendered only where asked), and
judge the result with the task's criterion.

The trajectory generator turns the action's via point and goal (``tasks.decode_action``) into a
smooth path of the grasp point: up and over to above the via point, down to it (grasp there if
the action says so), on to the goal (release there if it says so), and a short retreat. Each
segment is a minimum-jerk profile (zero velocity and acceleration at its ends), the equivalent
of Concept2Robot's DMP with its forcing term at zero; the arm follows it by inverse kinematics
and joint position control, 8 physics steps of 1/240 s per trajectory step.

:class:`C2REnv` also meets :class:`adapt2reward_sim.vmpc.PlanningEnv` (``step`` runs one goal
action), so the planner and evaluation code of the MetaWorld tasks run on it unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p

from .scene import EE_LINK, SceneSpec, World
from .tasks import Axes, Outcome, Pose, State, TaskSpec, decode_action, get_task
from .variants import VARIANTS, camera_for, distractors_for, styles_for

FRAMES = 49
SUBSTEPS = 8
SETTLE_STEPS = 40
HOME = np.array([-0.12, 0.0, 0.28])
# Trajectory steps (1-based) at which each segment ends.
_OVER, _DOWN, _MOVE = 14, 22, 42


@dataclass
class Episode:
    action: np.ndarray
    frames: np.ndarray | None
    """(k, 120, 160, 3) uint8: the frames after the steps asked for, in order."""
    success: bool
    outcome: Outcome


def min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` points after ``a`` ending at ``b`` on a minimum-jerk profile."""
    out = []
    for i in range(1, n + 1):
        s = i / n
        w = 10 * s**3 - 15 * s**4 + 6 * s**5
        out.append(a + (b - a) * w)
    return out


def trajectory(
    start: np.ndarray, via: np.ndarray, goal: np.ndarray, retreat: bool, carry: bool = False
) -> list[np.ndarray]:
    """The grasp point's 49 targets for one goal action; ``carry`` (a grasp at the via point)
    lifts 8 cm before moving across and sets down at the goal."""
    clear = max(float(via[2]) + 0.08, 0.12)
    over = np.array([via[0], via[1], clear])
    lift = np.array([start[0], start[1], max(float(start[2]), clear)])
    n_up = 4
    path = min_jerk(start, lift, n_up) + min_jerk(lift, over, _OVER - n_up)
    path += min_jerk(over, via, _DOWN - _OVER)
    if carry:
        top = max(float(via[2]), float(goal[2])) + 0.08
        up, across = via.copy(), goal.copy()
        up[2] = top
        across[2] = top
        path += min_jerk(via, up, 5) + min_jerk(up, across, 10)
        path += min_jerk(across, goal, _MOVE - _DOWN - 15)
    else:
        path += min_jerk(via, goal, _MOVE - _DOWN)
    # Unless it holds on to what it carries, the hand backs off upwards so that the last
    # frames show the objects.
    end = goal + np.array([0.0, 0.0, 0.1]) if retreat else goal
    path += min_jerk(goal, end, FRAMES - _MOVE)
    return path


def push_yaw(motion: np.ndarray) -> float:
    """The hand's yaw that puts its wide side (the fingers' axis) across the horizontal
    ``motion``, so that a push leads with the hand's narrow side (0 for no horizontal motion)."""
    if float(np.hypot(motion[0], motion[1])) < 0.01:
        return 0.0
    yaw = math.atan2(float(motion[1]), float(motion[0]))
    # The hand is symmetric under a half turn: keep the yaw within (-pi/2, pi/2].
    if yaw > math.pi / 2:
        yaw -= math.pi
    elif yaw <= -math.pi / 2:
        yaw += math.pi
    return yaw


class C2REnv:
    """A task in a variant; ``reset(seed)`` builds that seed's scene."""

    action_dim = 7
    observation_dim = 9
    frames_per_episode = FRAMES

    def __init__(self, task: str | TaskSpec, variant: str = "train") -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
        self.task = task if isinstance(task, TaskSpec) else get_task(task)
        self.variant = variant
        self.world = World()
        self._held: int | None = None  # constraint id
        self._held_name: str | None = None
        self._init: State = {}
        self._ee0 = HOME.copy()
        self._axes = Axes(np.array([0.0, 1.0]), np.array([-1.0, 0.0]))
        self._last: Outcome | None = None
        self.seed = -1
        self.resets = 0
        """Scenes built so far (each reset rebuilds the world)."""

    # ---- scene -------------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        self.seed = seed
        self.resets += 1
        key_id = sum((i + 1) * b for i, b in enumerate(self.task.key.encode()))
        rng = np.random.default_rng([seed, key_id])
        cam = camera_for(self.variant, seed)
        right, away = cam.ground_axes()
        self._axes = Axes(right, away)
        styles = styles_for(self.variant, seed)
        objects = self.task.layout(rng, styles, self._axes)
        spec = SceneSpec(cam, objects, distractors_for(self.variant, seed, objects))
        self._release()
        self.world.set_scene(spec)
        self._styles = styles
        held = [o for o in objects if o.held]
        if held:
            o = held[0]
            grip = np.array([o.xy[0], o.xy[1], o.z + o.style.size[2] - 0.01])  # type: ignore[operator]
            self.world.reset_arm(grip)
            self._attach(o.name)
        else:
            self.world.reset_arm(HOME)
        self.world.step(SETTLE_STEPS)
        self._init = self.state()
        self._ee0 = self.world.ee_position()
        self._last = None

    @property
    def axes(self) -> Axes:
        return self._axes

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def state(self) -> State:
        out = {}
        for pl in self.world.spec.objects:
            pos, quat = self.world.pose(pl.name)
            out[pl.name] = Pose(pos, quat)
        return out

    def observation(self) -> np.ndarray:
        """The RL state: the grasp point's start and the task's objects' initial positions
        (anchor first, up to two objects), metres / 0.3."""
        names = [self.task.anchor, *sorted(n for n in self._init if n != self.task.anchor)]
        feats = [self._ee0]
        for n in names[:2]:
            feats.append(self._init[n].pos)
        while len(feats) < 3:
            feats.append(np.zeros(3))
        return (np.concatenate(feats) / 0.3).astype(np.float32)

    # ---- grasping ----------------------------------------------------------------------------

    def _attach(self, name: str) -> None:
        w = self.world
        body = w.bodies[name]
        ls = p.getLinkState(w.robot, EE_LINK, computeForwardKinematics=True, physicsClientId=w.cid)
        ee_pos, ee_orn = ls[4], ls[5]
        obj_pos, obj_orn = p.getBasePositionAndOrientation(body, physicsClientId=w.cid)
        inv_pos, inv_orn = p.invertTransform(ee_pos, ee_orn)
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, obj_pos, obj_orn)
        for j in range(-1, p.getNumJoints(w.robot, physicsClientId=w.cid)):
            p.setCollisionFilterPair(w.robot, body, j, -1, 0, physicsClientId=w.cid)
        cid = p.createConstraint(
            w.robot,
            EE_LINK,
            body,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            rel_pos,
            (0, 0, 0),
            rel_orn,
            physicsClientId=w.cid,
        )
        p.changeConstraint(cid, maxForce=300.0, physicsClientId=w.cid)
        self._held, self._held_name = cid, name
        w.set_fingers(0.02)

    def _release(self) -> None:
        if self._held is None:
            return
        w = self.world
        p.removeConstraint(self._held, physicsClientId=w.cid)
        if self._held_name in w.bodies:
            body = w.bodies[self._held_name]  # type: ignore[index]
            for j in range(-1, p.getNumJoints(w.robot, physicsClientId=w.cid)):
                p.setCollisionFilterPair(w.robot, body, j, -1, 1, physicsClientId=w.cid)
        self._held, self._held_name = None, None
        w.set_fingers(0.04)

    def _try_grasp(self) -> None:
        """Grasps the task object the grasp point is at, if any (within its top face)."""
        ee = self.world.ee_position()
        for pl in self.world.spec.objects:
            pos, _ = self.world.pose(pl.name)
            st = self._styles[pl.name]
            reach = max(st.size[0], st.size[1]) + 0.01
            top = pos[2] + st.size[2]
            if np.linalg.norm(ee[:2] - pos[:2]) <= reach and top - 0.035 <= ee[2] <= top + 0.015:
                self._attach(pl.name)
                return

    # ---- episodes ----------------------------------------------------------------------------

    def run(self, action: np.ndarray, render: Sequence[int] = ()) -> Episode:
        """Runs one goal action from the current (reset) state; frames after the trajectory
        steps in ``render`` (1-based, 1..49) come back in that order."""
        anchor = self._init[self.task.anchor].pos
        via, goal, grip = decode_action(anchor, action)
        pick = abs(grip) > 1.0 / 3.0
        release = grip > 1.0 / 3.0
        # The hand backs off at the end unless it holds on to what it carries.
        retreat = release or not (pick or self._held)
        path = trajectory(self.world.ee_position(), via, goal, retreat, carry=pick)
        yaw = 0.0 if self._held is not None else push_yaw(goal - via)
        want = set(render)
        frames: dict[int, np.ndarray] = {}
        w = self.world
        w.set_fingers(0.04 if pick and self._held is None else (0.02 if self._held else 0.0))
        for i, target in enumerate(path, start=1):
            w.command_arm(target, yaw)
            w.step(SUBSTEPS)
            if i == _DOWN and pick and self._held is None:
                self._try_grasp()
                if self._held is None:
                    w.set_fingers(0.0)
            if i == _MOVE and release:
                self._release()
            if i in want:
                frames[i] = w.render()
        w.step(SETTLE_STEPS)
        outcome = self.task.criterion(self._init, self.state(), self._axes, self._styles)
        self._last = outcome
        stack = np.stack([frames[i] for i in render]) if render else None
        return Episode(np.asarray(action, dtype=np.float64), stack, outcome.success, outcome)

    def expert_action(self) -> np.ndarray:
        return self.task.expert(self._init, self._axes, self._styles, self._ee0)

    def run_expert(self, seed: int, render: Sequence[int] = (), noise: float = 0.0) -> Episode:
        """The scripted expert's episode from seed ``seed``, with uniform noise of ``noise``
        (normalised action units) on its action."""
        self.reset(seed)
        a = self.expert_action()
        if noise > 0:
            rng = np.random.default_rng([seed, 7])
            a = np.clip(a + rng.uniform(-noise, noise, a.shape), -1, 1)
        return self.run(a, render)

    # ---- PlanningEnv -------------------------------------------------------------------------

    def save_state(self) -> Any:
        return (
            p.saveState(physicsClientId=self.world.cid),
            self._held_name,
            dict(self._init),
            self._ee0.copy(),
        )

    def restore_state(self, state: Any) -> None:
        sid, held_name, init, ee0 = state
        self._release()
        p.restoreState(sid, physicsClientId=self.world.cid)
        if held_name is not None:
            self._attach(held_name)
        self._init, self._ee0, self._last = init, ee0, None

    def step(self, action: np.ndarray) -> None:
        self.run(action)

    def render(self) -> np.ndarray:
        return self.world.render()

    @property
    def ran(self) -> bool:
        """Whether an action ran since the last reset or restore."""
        return self._last is not None

    def success(self) -> bool:
        return bool(self._last is not None and self._last.success)

    def oracle_score(self) -> float:
        return 0.0 if self._last is None else float(self._last.progress)

    def close(self) -> None:
        self.world.close()
