"""The paper's seven MetaWorld tasks: instructions, MetaWorld 3 environments, criteria, experts.

Adapt2Reward (appendix, "Details of Evaluation") evaluates on DVD's tabletop tasks. DVD's scene
needs MuJoCo 2.0 and an old MetaWorld; here each task is mapped onto a MetaWorld 3.1.1
environment (``metaworld==3.1.1``, ``mujoco==3.3.0``):

============================================================  ==================  ===========
instruction (SSv2 label)                                      MetaWorld env       role
============================================================  ==================  ===========
closing drawer                                                drawer-close-v3     target
opening drawer                                                drawer-open-v3      source
moving the handle of the faucet                               faucet-open-v3      target
pushing cup from left to right                                push-v3 (cup)       target
pushing cup from right to left                                push-v3 (cup)       source
moving cup away from the camera                               push-v3 (cup)       target
poking cup so lightly that it doesn't or almost doesn't move  push-v3 (cup)       source
============================================================  ==================  ===========

"target" tasks are the four the paper evaluates; "source" tasks are the three whose robot videos
train the reward model in the task-generalisation experiment.

Success is decided from simulator state at the end of the 60-frame episode (plus, for poking,
quantities tracked during it); thresholds follow the paper's appendix where it gives them and
DVD's analysis code otherwise. Every threshold is a field of the task's criterion.

The scripted experts act once per frame (see ``env.py``: one frame = ``steps_per_frame``
MetaWorld steps with the same action). The drawer and faucet experts follow the waypoints of
``metaworld.policies`` (their ``_desired_pos`` where it is a static method); the cup experts are
simple waypoint controllers written here, since MetaWorld's push policy grabs the puck and
drags it to a goal rather than pushing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from adapt2reward_sim.metaworld.variants import TRAIN_CAMERA

FloatArray = npt.NDArray[np.float64]
SceneKind = Literal["drawer", "faucet", "cup"]
TaskRole = Literal["target", "source"]

CUP_SCALE = 1.4
"""The cup is MetaWorld's coffee mug (``objects/assets/mug.xml``) scaled by this factor, so that
it covers more than a handful of pixels at 180 x 120."""
CUP_RADIUS = 0.028 * CUP_SCALE
"""Radius of the cup's collision cylinder."""
CUP_HALF_HEIGHT = 0.033 * CUP_SCALE
"""Half height of the cup's collision cylinder; the cup body's origin is at its centre."""

RIGHT_XY: tuple[float, float] = tuple(float(v) for v in TRAIN_CAMERA.right_xy())  # type: ignore[assignment]
"""World (x, y) of the training camera's image-right direction on the table."""
AWAY_XY: tuple[float, float] = tuple(float(v) for v in TRAIN_CAMERA.forward_xy())  # type: ignore[assignment]
"""World (x, y) of the training camera's viewing direction on the table ("away from it")."""


# --------------------------------------------------------------------------------------------
# State seen by criteria and experts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Measures:
    """Task-relevant simulator quantities at one instant (metres, radians).

    Quantities a scene does not have are NaN (or ``None`` for the cup position).
    """

    tcp: FloatArray
    """Centre of the two fingertips."""
    hand: FloatArray
    """The ``hand`` body's position (what MetaWorld's observation and policies call hand_pos)."""
    obj: FloatArray
    """MetaWorld's object position (its observation's ``obs[4:7]``)."""
    drawer_opening: float = math.nan
    """How far the drawer is pulled out (0 = closed, 0.16 = fully open)."""
    faucet_angle: float = math.nan
    """The faucet handle's hinge angle (0 = its rest position)."""
    cup_pos: FloatArray | None = None
    """The cup's centre."""
    cup_upright: float = math.nan
    """Cosine of the cup's tilt (1 = upright)."""
    gripper_cup_distance: float = math.nan
    """Smallest distance between the gripper's collision geoms and the cup (0 when touching)."""


@dataclass
class EpisodeTrack:
    """Quantities accumulated over an episode (updated after every MetaWorld step)."""

    touched_cup: bool = False
    """Whether any robot geom was in contact with the cup at some step."""
    min_gripper_cup_distance: float = math.inf
    """Smallest gripper-to-cup distance at any frame."""
    max_cup_displacement: float = 0.0
    """Largest horizontal distance of the cup from its initial position at any step."""

    def copy(self) -> EpisodeTrack:
        return EpisodeTrack(
            self.touched_cup, self.min_gripper_cup_distance, self.max_cup_displacement
        )


@dataclass(frozen=True)
class CriterionResult:
    success: bool
    values: dict[str, float | bool] = field(default_factory=dict)
    """The quantities the decision was made on (for logging and failure analysis)."""


class Criterion(Protocol):
    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        """Whether the episode met the task, and the quantities that decided it."""
        ...

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        """A graded measure of progress (metres or radians; higher is better), for oracle
        rewards: it increases toward and past the success threshold."""
        ...

    def describe(self) -> str: ...


# --------------------------------------------------------------------------------------------
# Criteria
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DrawerClosed:
    """Closing drawer (paper): the drawer starts open at 0.07 and ends pushed in below 0.05."""

    max_final_opening: float = 0.05

    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        ok = end.drawer_opening < self.max_final_opening
        return CriterionResult(
            bool(ok),
            {"start_opening": start.drawer_opening, "final_opening": end.drawer_opening},
        )

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        return float(start.drawer_opening - end.drawer_opening)  # how far it was pushed in

    def describe(self) -> str:
        return f"final drawer opening < {self.max_final_opening} m"


@dataclass(frozen=True)
class DrawerOpened:
    """Opening drawer (DVD's "drawer moved > 0.06"): pulled out at least 0.06 further."""

    min_opened_by: float = 0.06

    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        delta = end.drawer_opening - start.drawer_opening
        return CriterionResult(
            bool(delta >= self.min_opened_by),
            {
                "start_opening": start.drawer_opening,
                "final_opening": end.drawer_opening,
                "opened_by": delta,
            },
        )

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        return float(end.drawer_opening - start.drawer_opening)

    def describe(self) -> str:
        return f"final drawer opening >= start + {self.min_opened_by} m"


@dataclass(frozen=True)
class FaucetHandleMoved:
    """Moving the handle of the faucet (paper): the handle turned by more than 0.01 from 0.

    Either direction counts, as in the instruction (DVD's faucet_left/faucet_right).
    """

    min_abs_angle_change: float = 0.01

    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        delta = end.faucet_angle - start.faucet_angle
        return CriterionResult(
            bool(abs(delta) > self.min_abs_angle_change),
            {"start_angle": start.faucet_angle, "final_angle": end.faucet_angle, "turned": delta},
        )

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        return float(abs(end.faucet_angle - start.faucet_angle))

    def describe(self) -> str:
        return f"|final - start handle angle| > {self.min_abs_angle_change} rad"


def _cup_displacement(start: Measures, end: Measures) -> FloatArray:
    assert start.cup_pos is not None and end.cup_pos is not None
    return np.asarray(end.cup_pos[:2] - start.cup_pos[:2], dtype=np.float64)


@dataclass(frozen=True)
class CupMoved:
    """The cup's final horizontal displacement along ``direction`` is at least ``min_distance``.

    ``direction`` is a unit vector on the table (world x, y) fixed by the training camera (so
    "left to right" means the same world motion in every variant). ``max_lateral`` optionally
    bounds the displacement across it (DVD's "forward" check); ``min_upright`` requires the cup
    to end standing (cosine of its tilt), so knocking it over does not count as pushing it.
    """

    direction: tuple[float, float]
    min_distance: float
    max_lateral: float | None = None
    min_upright: float | None = 0.9

    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        d = _cup_displacement(start, end)
        u = np.asarray(self.direction, dtype=np.float64)
        along = float(d @ u)
        lateral = float(abs(d[0] * u[1] - d[1] * u[0]))
        ok = along >= self.min_distance
        if self.max_lateral is not None:
            ok = ok and lateral < self.max_lateral
        if self.min_upright is not None:
            ok = ok and end.cup_upright >= self.min_upright
        return CriterionResult(
            bool(ok), {"along": along, "lateral": lateral, "upright": end.cup_upright}
        )

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        """Progress along ``direction``, up to twice ``min_distance`` (a cup thrown further
        is no better), less the lateral excess; a toppled cup scores at most 0 (no better
        than not having moved it); every success scores above every failure (+1), so an
        oracle planner picks a success whenever its candidates hold one."""
        result = self.evaluate(start, end, track)
        values = result.values
        score = min(float(values["along"]), 2.0 * self.min_distance)
        if self.max_lateral is not None:
            score -= max(0.0, float(values["lateral"]) - self.max_lateral)
        if self.min_upright is not None and end.cup_upright < self.min_upright:
            score -= 2.0 * self.min_distance
        if result.success:
            score += 1.0
        return score

    def describe(self) -> str:
        text = f"cup displacement along ({self.direction[0]:.3f}, {self.direction[1]:.3f}) >= "
        text += f"{self.min_distance} m"
        if self.max_lateral is not None:
            text += f", |lateral| < {self.max_lateral} m"
        if self.min_upright is not None:
            text += f", cup upright (cos tilt >= {self.min_upright})"
        return text


@dataclass(frozen=True)
class CupPoked:
    """Poking cup so lightly that it doesn't or almost doesn't move.

    The gripper touched the cup (a contact at some step, or came within ``touch_distance`` at
    some frame) and the cup never moved more than ``max_displacement`` from where it started
    (horizontally, at any step) and still stands.
    """

    max_displacement: float = 0.02
    touch_distance: float = 0.01
    min_upright: float | None = 0.9

    def evaluate(self, start: Measures, end: Measures, track: EpisodeTrack) -> CriterionResult:
        final = float(np.linalg.norm(_cup_displacement(start, end)))
        touched = track.touched_cup or track.min_gripper_cup_distance <= self.touch_distance
        moved = max(track.max_cup_displacement, final)
        ok = touched and moved <= self.max_displacement
        if self.min_upright is not None:
            ok = ok and end.cup_upright >= self.min_upright
        return CriterionResult(
            bool(ok),
            {
                "touched": bool(touched),
                "min_distance": track.min_gripper_cup_distance,
                "max_displacement": moved,
                "upright": end.cup_upright,
            },
        )

    def score(self, start: Measures, end: Measures, track: EpisodeTrack) -> float:
        values = self.evaluate(start, end, track).values
        moved = float(values["max_displacement"])
        if values["touched"]:
            score = self.max_displacement - moved  # > 0 when it hardly moved
        else:  # never touched: the closer the better, below every touched episode that
            # kept the cup still
            score = -float(track.min_gripper_cup_distance) - moved
        if self.min_upright is not None and end.cup_upright < self.min_upright:
            score -= 1.0
        return score

    def describe(self) -> str:
        return (
            f"gripper touched the cup (contact or within {self.touch_distance} m) and the cup "
            f"moved at most {self.max_displacement} m at any time"
        )


# --------------------------------------------------------------------------------------------
# Experts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExpertView:
    """What a scripted expert sees at the start of a frame."""

    measures: Measures
    cup_start: FloatArray | None
    """The cup's position at the start of the episode."""
    track: EpisodeTrack
    metres_per_action: float
    """How far one frame of a full (1.0) action moves the hand target (steps x action scale)."""


Expert = Callable[[ExpertView], np.ndarray]


def _move(
    frm: FloatArray, to: FloatArray, metres_per_action: float, gain: float = 0.7
) -> FloatArray:
    """The xyz action that covers ``gain`` of the way from ``frm`` to ``to`` in one frame."""
    return np.clip((np.asarray(to) - np.asarray(frm)) * gain / metres_per_action, -1.0, 1.0)


def _action(xyz: FloatArray, grip: float) -> np.ndarray:
    return np.concatenate([xyz, [grip]]).astype(np.float32)


@dataclass(frozen=True)
class DrawerCloseExpert:
    """``metaworld.policies.SawyerDrawerCloseV3Policy``'s waypoints, gripper closed."""

    gain: float = 0.7

    def __call__(self, view: ExpertView) -> np.ndarray:
        from metaworld.policies.sawyer_drawer_close_v3_policy import SawyerDrawerCloseV3Policy

        m = view.measures
        target = SawyerDrawerCloseV3Policy._desired_pos({"hand_pos": m.hand, "drwr_pos": m.obj})
        return _action(_move(m.hand, target, view.metres_per_action, self.gain), 1.0)


@dataclass(frozen=True)
class DrawerOpenExpert:
    """``metaworld.policies.SawyerDrawerOpenV3Policy``'s waypoints, gripper open.

    Above the handle, drop onto it, then pull toward a point 6 cm in front of it. Unlike MetaWorld's
    policy it stops pulling once the drawer is out by ``stop_opening`` (MetaWorld's keeps
    yanking the drawer past its joint limit).
    """

    gain: float = 0.7
    pull_gain: float = 1.0
    stop_opening: float = 0.15

    def __call__(self, view: ExpertView) -> np.ndarray:
        m = view.measures
        hand = m.hand
        drawer = m.obj + np.array([0.0, 0.0, -0.02])
        mpa = view.metres_per_action
        if np.linalg.norm(hand[:2] - drawer[:2]) > 0.06:
            xyz = _move(hand, drawer + np.array([0.0, 0.0, 0.3]), mpa, self.gain)
        elif abs(hand[2] - drawer[2]) > 0.04:
            xyz = _move(hand, drawer, mpa, self.gain)
        else:
            xyz = _move(hand, drawer + np.array([0.0, -0.06, 0.0]), mpa, self.pull_gain)
            if m.drawer_opening >= self.stop_opening:
                xyz = np.zeros(3)
        return _action(xyz, -1.0)


@dataclass(frozen=True)
class FaucetExpert:
    """``metaworld.policies.SawyerFaucetOpenV3Policy``'s waypoints: beside the handle's tip,
    then sweep it sideways, which turns the handle."""

    gain: float = 0.7

    def __call__(self, view: ExpertView) -> np.ndarray:
        from metaworld.policies.sawyer_faucet_open_v3_policy import SawyerFaucetOpenV3Policy

        m = view.measures
        target = SawyerFaucetOpenV3Policy._desired_pos({"hand_pos": m.hand, "faucet_pos": m.obj})
        return _action(_move(m.hand, target, view.metres_per_action, self.gain), 1.0)


@dataclass(frozen=True)
class CupPushExpert:
    """Push the cup along ``direction`` by ``distance`` with closed fingers, then lift away.

    Waypoints (stateless, on the fingertip centre): above a point behind the cup, down to just
    above the table, push through the cup's centre line; if the cup slides off the line, lift
    and re-approach. The fingers push low (``push_height``) so that the cup does not tip.
    """

    direction: tuple[float, float]
    distance: float
    push_height: float = 0.015
    safe_height: float = 0.11
    standoff: float = 0.035
    gain: float = 0.7
    push_speed: float = 0.6

    def __call__(self, view: ExpertView) -> np.ndarray:
        m = view.measures
        assert m.cup_pos is not None and view.cup_start is not None
        mpa = view.metres_per_action
        u = np.asarray(self.direction, dtype=np.float64)
        tcp = m.tcp
        cup = m.cup_pos[:2]
        progress = float((cup - view.cup_start[:2]) @ u)
        rel = tcp[:2] - cup
        along = float(rel @ u)
        lateral_vec = rel - along * u
        lateral = float(np.linalg.norm(lateral_vec))
        behind = cup - u * (CUP_RADIUS + self.standoff)

        if progress >= self.distance:  # done: lift and hold behind the cup
            if tcp[2] < self.safe_height - 0.02:
                target = np.array([*(tcp[:2] - u * 0.01), self.safe_height])
            else:
                target = np.array([*(cup - u * (CUP_RADIUS + 0.06)), self.safe_height])
            return _action(_move(tcp, target, mpa, self.gain), 1.0)
        low = tcp[2] < self.push_height + 0.025
        if not low:
            near = np.linalg.norm(tcp[:2] - behind)
            if near > 0.015:
                if tcp[2] < self.safe_height - 0.02 and np.linalg.norm(rel) < CUP_RADIUS + 0.06:
                    target = np.array([tcp[0], tcp[1], self.safe_height])  # lift first
                else:
                    target = np.array([*behind, self.safe_height])
            else:
                target = np.array([*behind, self.push_height])
            return _action(_move(tcp, target, mpa, self.gain), 1.0)
        if along < -CUP_RADIUS and lateral < 0.015:
            # Push: aim through the cup's centre line, a fixed step ahead.
            goal_xy = tcp[:2] + u * self.push_speed * mpa - lateral_vec
            target = np.array([*goal_xy, self.push_height])
            return _action(_move(tcp, target, mpa, 1.0), 1.0)
        target = np.array([tcp[0], tcp[1], self.safe_height])  # misaligned: lift
        return _action(_move(tcp, target, mpa, self.gain), 1.0)


@dataclass(frozen=True)
class CupPokeExpert:
    """Approach the cup like ``CupPushExpert``, creep until the fingers touch it, withdraw."""

    direction: tuple[float, float]
    push_height: float = 0.015
    safe_height: float = 0.11
    standoff: float = 0.035
    gain: float = 0.7
    creep: float = 0.004
    """How far the fingers advance per frame while creeping toward the cup (metres)."""

    def __call__(self, view: ExpertView) -> np.ndarray:
        m = view.measures
        assert m.cup_pos is not None
        mpa = view.metres_per_action
        u = np.asarray(self.direction, dtype=np.float64)
        tcp = m.tcp
        cup = m.cup_pos[:2]
        behind = cup - u * (CUP_RADIUS + self.standoff)
        touched = view.track.touched_cup or view.track.min_gripper_cup_distance <= 0.002
        if touched:  # withdraw: back and up
            target = np.array([*(cup - u * (CUP_RADIUS + 0.08)), self.safe_height])
            return _action(_move(tcp, target, mpa, self.gain), 1.0)
        low = tcp[2] < self.push_height + 0.025
        if not low:
            if np.linalg.norm(tcp[:2] - behind) > 0.015:
                target = np.array([*behind, self.safe_height])
            else:
                target = np.array([*behind, self.push_height])
            return _action(_move(tcp, target, mpa, self.gain), 1.0)
        target = np.array([*(tcp[:2] + u * self.creep), self.push_height])
        return _action(_move(tcp, target, mpa, 1.0), 1.0)


# --------------------------------------------------------------------------------------------
# Task table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskSpec:
    """One task: its instruction, MetaWorld environment, initial state, criterion, expert."""

    key: str
    instruction: str
    env_name: str
    scene: SceneKind
    role: TaskRole
    criterion: Criterion
    expert: Expert
    object_xy: tuple[float, float]
    """Nominal position of the task object on the table (drawer/faucet base, cup centre)."""
    hand_start: tuple[float, float, float] = (0.0, 0.6, 0.2)
    drawer_opening: float = 0.07
    """Initial drawer opening (drawer scenes): DVD starts every episode with it at 0.07."""

    def success(self, start: Measures, end: Measures, track: EpisodeTrack) -> bool:
        return self.criterion.evaluate(start, end, track).success


CUP_XY = (0.0, 0.66)
"""Where the cup stands at the start of every cup task (the same place, as in DVD, so the
first frame does not give away the direction of the task)."""

_TASK_LIST: tuple[TaskSpec, ...] = (
    TaskSpec(
        key="close_drawer",
        instruction="closing drawer",
        env_name="drawer-close-v3",
        scene="drawer",
        role="target",
        criterion=DrawerClosed(max_final_opening=0.05),
        expert=DrawerCloseExpert(),
        object_xy=(0.0, 0.9),
    ),
    TaskSpec(
        key="open_drawer",
        instruction="opening drawer",
        env_name="drawer-open-v3",
        scene="drawer",
        role="source",
        criterion=DrawerOpened(min_opened_by=0.06),
        expert=DrawerOpenExpert(),
        object_xy=(0.0, 0.9),
    ),
    TaskSpec(
        key="move_faucet_handle",
        instruction="moving the handle of the faucet",
        env_name="faucet-open-v3",
        scene="faucet",
        role="target",
        criterion=FaucetHandleMoved(min_abs_angle_change=0.01),
        expert=FaucetExpert(),
        object_xy=(0.0, 0.82),
        hand_start=(0.0, 0.5, 0.2),
    ),
    TaskSpec(
        key="push_cup_left_to_right",
        instruction="pushing cup from left to right",
        env_name="push-v3",
        scene="cup",
        role="target",
        criterion=CupMoved(direction=RIGHT_XY, min_distance=0.05),
        expert=CupPushExpert(direction=RIGHT_XY, distance=0.08),
        object_xy=CUP_XY,
    ),
    TaskSpec(
        key="push_cup_right_to_left",
        instruction="pushing cup from right to left",
        env_name="push-v3",
        scene="cup",
        role="source",
        criterion=CupMoved(direction=(-RIGHT_XY[0], -RIGHT_XY[1]), min_distance=0.05),
        expert=CupPushExpert(direction=(-RIGHT_XY[0], -RIGHT_XY[1]), distance=0.08),
        object_xy=CUP_XY,
    ),
    TaskSpec(
        key="push_cup_away",
        instruction="moving cup away from the camera",
        env_name="push-v3",
        scene="cup",
        role="target",
        criterion=CupMoved(direction=AWAY_XY, min_distance=0.10, max_lateral=0.05),
        expert=CupPushExpert(direction=AWAY_XY, distance=0.13),
        object_xy=CUP_XY,
    ),
    TaskSpec(
        key="poke_cup",
        instruction="poking cup so lightly that it doesn't or almost doesn't move",
        env_name="push-v3",
        scene="cup",
        role="source",
        criterion=CupPoked(max_displacement=0.02, touch_distance=0.01),
        expert=CupPokeExpert(direction=RIGHT_XY),
        object_xy=CUP_XY,
    ),
)

TASKS: dict[str, TaskSpec] = {t.key: t for t in _TASK_LIST}
"""The seven tasks by key."""
TARGET_TASKS: tuple[str, ...] = tuple(t.key for t in _TASK_LIST if t.role == "target")
"""The four tasks the paper evaluates (environment and task generalisation)."""
SOURCE_TASKS: tuple[str, ...] = tuple(t.key for t in _TASK_LIST if t.role == "source")
"""The three tasks whose robot videos train the model in the task-generalisation experiment."""


def get_task(name: str | TaskSpec) -> TaskSpec:
    """A task by key (``close_drawer``) or by instruction (``closing drawer``)."""
    if isinstance(name, TaskSpec):
        return name
    if name in TASKS:
        return TASKS[name]
    for t in _TASK_LIST:
        if t.instruction == name:
            return t
    raise KeyError(f"unknown task {name!r}; known: {sorted(TASKS)}")
