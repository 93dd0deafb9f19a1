"""The Concept2Robot-style tasks: Something-Something-v2 labels, each with the objects it needs
placed at random within per-task bounds, a success criterion on the simulator state (initial
and final poses, in the camera's ground axes where the label is camera-relative) and a scripted
expert that gives the one goal action that passes it.

Twelve tasks train the reward model (``TRAIN_TASKS``); the rest are held out (``HELDOUT_TASKS``),
as the paper's Section 4.5 trains on 12 robot tasks and evaluates on seen and unseen ones. The
held-out tasks put known verbs on other objects (the cup and the box where training had the box
and the book), the paper's "change objects" table.

Action (7-D, each in [-1, 1]), relative to the task's main object (the anchor, its initial
position): ``a[0:2]`` the via point's offset in x, y (x 0.12 m), ``a[2]`` the via point's height
(0 to 0.2 m above the table), ``a[3:6]`` the goal's offset from the via point (x 0.2, 0.2,
0.15 m), ``a[6]`` the gripper: above 1/3 grasp at the via point and release at the goal (or
release at the goal what is held from the start), below -1/3 grasp at the via point and hold,
in between push with the closed gripper and keep holding what is held.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .scene import ObjectStyle, Placement

VIA_XY = 0.12
VIA_Z = (0.0, 0.2)
GOAL_RANGE = np.array([0.2, 0.2, 0.15])
GRIP_PICK_PLACE = 1.0
GRIP_HOLD = -1.0
GRIP_PUSH = 0.0
PUSH_Z = 0.018
"""Height of the grasp point above the support when pushing a 5 cm box."""


@dataclass(frozen=True)
class Pose:
    pos: np.ndarray
    quat: np.ndarray

    @property
    def up_tilt_deg(self) -> float:
        """Angle between the body's z axis and the world's, in degrees."""
        x, y = float(self.quat[0]), float(self.quat[1])
        zz = 1.0 - 2.0 * (x * x + y * y)
        return math.degrees(math.acos(max(-1.0, min(1.0, zz))))


State = dict[str, Pose]
"""Poses of the task's objects by name."""


@dataclass(frozen=True)
class Axes:
    """The camera's ground axes (unit vectors on the table plane)."""

    right: np.ndarray
    away: np.ndarray


@dataclass(frozen=True)
class Outcome:
    success: bool
    progress: float
    """A dense score in [0, 1] from the state (the oracle of planners; 1 at success)."""
    values: dict[str, float]


Layout = Callable[[np.random.Generator, dict[str, ObjectStyle], Axes], list[Placement]]
Criterion = Callable[[State, State, Axes, dict[str, ObjectStyle]], Outcome]
Expert = Callable[[State, Axes, dict[str, ObjectStyle], np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TaskSpec:
    key: str
    instruction: str
    split: str  # "train" or "heldout"
    anchor: str
    layout: Layout
    criterion: Criterion
    expert: Expert
    """The expert's goal action from the initial state, the axes, the styles and the grasp
    point's start position."""


def encode_action(anchor: np.ndarray, via: np.ndarray, goal: np.ndarray, grip: float) -> np.ndarray:
    """The normalised action whose via point and goal are ``via`` and ``goal`` (absolute)."""
    a = np.zeros(7)
    a[0:2] = (via[:2] - anchor[:2]) / VIA_XY
    a[2] = (via[2] - VIA_Z[0]) / (VIA_Z[1] - VIA_Z[0]) * 2.0 - 1.0
    a[3:6] = (goal - via) / GOAL_RANGE
    a[6] = grip
    return np.clip(a, -1.0, 1.0)


def decode_action(anchor: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(via, goal, grip) of a normalised action (clipped to [-1, 1])."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    via = np.array(
        [
            anchor[0] + a[0] * VIA_XY,
            anchor[1] + a[1] * VIA_XY,
            VIA_Z[0] + (a[2] + 1.0) / 2.0 * (VIA_Z[1] - VIA_Z[0]),
        ]
    )
    goal = via + a[3:6] * GOAL_RANGE
    goal[2] = max(goal[2], 0.0)
    return via, goal, float(a[6])


# ---- layouts ---------------------------------------------------------------------------------


def _xy(rng: np.random.Generator, x: tuple[float, float], y: tuple[float, float]) -> np.ndarray:
    return np.array([rng.uniform(*x), rng.uniform(*y)])


def _on_axes(axes: Axes, r: float, a: float) -> np.ndarray:
    """The table point ``r`` along the camera's right and ``a`` away from it, from the centre."""
    return r * axes.right + a * axes.away


def _place(
    name: str,
    styles: dict[str, ObjectStyle],
    xy: np.ndarray,
    yaw: float = 0.0,
    z: float | None = None,
    held: bool = False,
) -> Placement:
    return Placement(name, styles[name], (float(xy[0]), float(xy[1])), yaw, z, held)


def _yaw(rng: np.random.Generator, limit_deg: float) -> float:
    return math.radians(float(rng.uniform(-limit_deg, limit_deg)))


def push_layout(obj: str, side: str) -> Layout:
    """``obj`` alone, started on the side it is pushed from (``right``/``left``/``near``/``far``),
    so that the push has room."""

    def layout(rng: np.random.Generator, st: dict[str, ObjectStyle], axes: Axes) -> list[Placement]:
        along = rng.uniform(0.02, 0.12) * (1 if side in ("right", "far") else -1)
        across = rng.uniform(-0.08, 0.08)
        if side in ("right", "left"):
            xy = _on_axes(axes, along, across)
        else:
            xy = _on_axes(axes, across, along)
        return [_place(obj, st, xy + np.array([-0.02, 0.0]), yaw=_yaw(rng, 40))]

    return layout


def lone_layout(obj: str, held: bool = False) -> Layout:
    """``obj`` on the table at random (or held by the gripper 12-18 cm above it)."""

    def layout(rng: np.random.Generator, st: dict[str, ObjectStyle], axes: Axes) -> list[Placement]:
        xy = _xy(rng, (-0.1, 0.08), (-0.12, 0.12))
        if held:
            z = float(rng.uniform(0.12, 0.18))
            return [_place(obj, st, xy, yaw=0.0, z=z, held=True)]
        return [_place(obj, st, xy, yaw=_yaw(rng, 20))]

    return layout


def beside_book_layout(obj: str, held: bool = False) -> Layout:
    """The book and ``obj`` beside it (10-15 cm apart), or ``obj`` held above the table."""

    def layout(rng: np.random.Generator, st: dict[str, ObjectStyle], axes: Axes) -> list[Placement]:
        book = _xy(rng, (-0.08, 0.06), (-0.1, 0.1))
        ang = rng.uniform(0, 2 * math.pi)
        d = rng.uniform(0.1, 0.15)
        obj_xy = book + d * np.array([math.cos(ang), math.sin(ang)])
        out = [_place("book", st, book, yaw=_yaw(rng, 20))]
        if held:
            out.append(_place(obj, st, obj_xy, z=float(rng.uniform(0.12, 0.16)), held=True))
        else:
            out.append(_place(obj, st, obj_xy, yaw=_yaw(rng, 30)))
        return out

    return layout


def on_book_layout(
    rng: np.random.Generator, st: dict[str, ObjectStyle], axes: Axes
) -> list[Placement]:
    """The box resting on the book, off-centre."""
    book = _xy(rng, (-0.06, 0.06), (-0.08, 0.08))
    bs = st["book"].size
    off = np.array([rng.uniform(-0.3, 0.3) * bs[0], rng.uniform(-0.3, 0.3) * bs[1]])
    z = 2 * bs[2] + st["box"].size[2] + 0.001
    return [
        _place("book", st, book, yaw=0.0),
        _place("box", st, book + off, yaw=_yaw(rng, 30), z=z),
    ]


def two_boxes_layout(near: bool) -> Layout:
    """The red box and the blue box, 11-14 cm apart (``near``) or 18-24 cm apart."""

    def layout(rng: np.random.Generator, st: dict[str, ObjectStyle], axes: Axes) -> list[Placement]:
        mid = _xy(rng, (-0.06, 0.04), (-0.06, 0.06))
        d = rng.uniform(0.11, 0.14) if near else rng.uniform(0.18, 0.24)
        ang = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(ang), math.sin(ang)])
        return [
            _place("box", st, mid + 0.5 * d * u, yaw=_yaw(rng, 40)),
            _place("box2", st, mid - 0.5 * d * u, yaw=_yaw(rng, 40)),
        ]

    return layout


# ---- criteria --------------------------------------------------------------------------------

PUSH_DISTANCE = 0.08
LIFT_HEIGHT = 0.08
LOWER_HEIGHT = 0.06


def _upright(obj: str, final: State, st: dict[str, ObjectStyle]) -> bool:
    """A cup must end upright (tilted under 30 degrees); boxes and books may lie any way."""
    return st[obj].shape != "cylinder" or final[obj].up_tilt_deg < 30.0


def push_criterion(obj: str, axis: str, sign: float) -> Criterion:
    """``obj`` moved at least 8 cm along the camera's ``axis`` (right or away) times ``sign``,
    still on the table and (a cup) upright."""

    def crit(init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]) -> Outcome:
        d = final[obj].pos[:2] - init[obj].pos[:2]
        u = axes.right if axis == "right" else axes.away
        moved = float(sign * d @ u)
        on_table = bool(final[obj].pos[2] > 0.0)
        upright = _upright(obj, final, st)
        ok = moved >= PUSH_DISTANCE and on_table and upright
        return Outcome(
            ok,
            float(np.clip(moved / PUSH_DISTANCE, 0, 1)) * (1.0 if upright else 0.5),
            {"moved": moved, "upright": float(upright), "on_table": float(on_table)},
        )

    return crit


def _on_book(obj: str, final: State, st: dict[str, ObjectStyle]) -> tuple[bool, float]:
    """Whether ``obj`` rests on the book (its centre over the book's footprint, its bottom at
    the book's top), and its horizontal distance to the book's centre."""
    book, o = final["book"], final[obj]
    bs = st["book"].size
    yaw = _yaw_of(book.quat)
    rel = o.pos[:2] - book.pos[:2]
    c, s = math.cos(-yaw), math.sin(-yaw)
    local = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    inside = bool(abs(local[0]) <= bs[0] and abs(local[1]) <= bs[1])
    bottom = o.pos[2] - st[obj].size[2]
    top = book.pos[2] + bs[2]
    resting = bool(abs(bottom - top) < 0.015)
    return inside and resting, float(np.linalg.norm(rel))


def _yaw_of(quat: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def onto_book_criterion(obj: str) -> Criterion:
    def crit(init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]) -> Outcome:
        on, dist = _on_book(obj, final, st)
        upright = _upright(obj, final, st)
        ok = on and upright
        d0 = float(np.linalg.norm(init[obj].pos[:2] - init["book"].pos[:2]))
        progress = 1.0 if ok else 0.9 * float(np.clip(1 - dist / max(d0, 1e-6), 0, 1))
        return Outcome(ok, progress, {"on_book": float(on), "distance": dist})

    return crit


def off_book_criterion(
    init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]
) -> Outcome:
    on, dist = _on_book("box", final, st)
    bottom = final["box"].pos[2] - st["box"].size[2]
    on_table = bool(bottom < 0.01 and final["box"].pos[2] > 0.0)
    ok = (not on) and on_table
    return Outcome(ok, 1.0 if ok else float(np.clip(dist / 0.12, 0, 0.9)), {"on_book": float(on)})


def lift_criterion(obj: str) -> Criterion:
    def crit(init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]) -> Outcome:
        dz = float(final[obj].pos[2] - init[obj].pos[2])
        return Outcome(dz >= LIFT_HEIGHT, float(np.clip(dz / LIFT_HEIGHT, 0, 1)), {"dz": dz})

    return crit


def lower_criterion(obj: str) -> Criterion:
    def crit(init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]) -> Outcome:
        dz = float(init[obj].pos[2] - final[obj].pos[2])
        return Outcome(dz >= LOWER_HEIGHT, float(np.clip(dz / LOWER_HEIGHT, 0, 1)), {"dz": dz})

    return crit


def box_distance_criterion(farther: bool) -> Criterion:
    def crit(init: State, final: State, axes: Axes, st: dict[str, ObjectStyle]) -> Outcome:
        d0 = float(np.linalg.norm(init["box"].pos[:2] - init["box2"].pos[:2]))
        d1 = float(np.linalg.norm(final["box"].pos[:2] - final["box2"].pos[:2]))
        change = d1 - d0 if farther else d0 - d1
        # Pushing the other box away does not count: it must stay within 3 cm of its place.
        still = float(np.linalg.norm(final["box2"].pos[:2] - init["box2"].pos[:2])) < 0.03
        ok = change >= PUSH_DISTANCE and still
        return Outcome(
            ok,
            float(np.clip(change / PUSH_DISTANCE, 0, 1)) * (1.0 if still else 0.5),
            {"distance_change": change, "other_still": float(still)},
        )

    return crit


# ---- experts ---------------------------------------------------------------------------------


def push_expert(obj: str, axis: str, sign: float) -> Expert:
    def expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
        u = sign * (axes.right if axis == "right" else axes.away)
        c = s[obj].pos
        back = max(st[obj].size[0], st[obj].size[1]) + 0.025
        # A cup is pushed lower than its centre of mass, a flat book at most at its top.
        z = 0.6 * st[obj].size[2] if st[obj].shape == "cylinder" else PUSH_Z
        via = np.array([*(c[:2] - back * u), min(z, 1.4 * st[obj].size[2])])
        goal = via + np.array([*(0.16 * u), 0.0])
        return encode_action(c, via, goal, GRIP_PUSH)

    return expert


def _grasp_point(pose: Pose, style: ObjectStyle) -> np.ndarray:
    """Where the grasp point goes to pick the object: at its top."""
    return np.array([pose.pos[0], pose.pos[1], pose.pos[2] + style.size[2] - 0.01])


def onto_book_expert(obj: str) -> Expert:
    def expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
        via = _grasp_point(s[obj], st[obj])
        book = s["book"].pos
        goal = np.array([book[0], book[1], 2 * st["book"].size[2] + 2 * st[obj].size[2] + 0.01])
        return encode_action(s[obj].pos, via, goal, GRIP_PICK_PLACE)

    return expert


def drop_onto_book_expert(
    s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray
) -> np.ndarray:
    via = ee.copy()
    book = s["book"].pos
    goal = np.array([book[0], book[1], 2 * st["book"].size[2] + 2 * st["box"].size[2] + 0.04])
    return encode_action(s["box"].pos, via, goal, GRIP_PICK_PLACE)


def off_book_expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
    book, box = s["book"].pos, s["box"].pos
    # Push towards the nearer long edge of the book (across its width).
    u = np.array([0.0, 1.0 if box[1] >= book[1] else -1.0])
    back = st["box"].size[0] + 0.03
    z = 2 * st["book"].size[2] + PUSH_Z
    via = np.array([*(box[:2] - back * u), z])
    goal = via + np.array([*(0.18 * u), 0.0])
    return encode_action(box, via, goal, GRIP_PUSH)


def lift_expert(obj: str) -> Expert:
    def expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
        via = _grasp_point(s[obj], st[obj])
        return encode_action(s[obj].pos, via, via + np.array([0, 0, 0.14]), GRIP_HOLD)

    return expert


def lower_expert(obj: str) -> Expert:
    def expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
        via = ee.copy()
        goal = via.copy()
        goal[2] = max(0.02, via[2] - 0.12)
        return encode_action(s[obj].pos, via, goal, GRIP_PUSH)

    return expert


def box_distance_expert(farther: bool) -> Expert:
    def expert(s: State, axes: Axes, st: dict[str, ObjectStyle], ee: np.ndarray) -> np.ndarray:
        a, b = s["box"].pos, s["box2"].pos
        d = a[:2] - b[:2]
        dist = float(np.linalg.norm(d))
        u = d / dist if farther else -d / dist
        length = 0.15 if farther else max(0.0, dist - 0.075)
        back = st["box"].size[0] + 0.02
        via = np.array([*(a[:2] - back * u), PUSH_Z])
        goal = via + np.array([*(length * u), 0.0])
        return encode_action(a, via, goal, GRIP_PUSH)

    return expert


def _task(
    key: str, instruction: str, split: str, anchor: str, layout: Layout, crit: Criterion, ex: Expert
) -> TaskSpec:
    return TaskSpec(key, instruction, split, anchor, layout, crit, ex)


def _push(key: str, obj: str, label: str, axis: str, sign: float, split: str) -> TaskSpec:
    side = {("right", 1): "left", ("right", -1): "right", ("away", 1): "near", ("away", -1): "far"}
    return _task(
        key,
        label,
        split,
        obj,
        push_layout(obj, side[(axis, int(sign))]),
        push_criterion(obj, axis, sign),
        push_expert(obj, axis, sign),
    )


TASK_LIST: tuple[TaskSpec, ...] = (
    _push("push_box_left_to_right", "box", "pushing box from left to right", "right", 1, "train"),
    _push("push_box_right_to_left", "box", "pushing box from right to left", "right", -1, "train"),
    _push("move_box_away", "box", "moving box away from the camera", "away", 1, "train"),
    _push("move_box_towards", "box", "moving box towards the camera", "away", -1, "train"),
    _task(
        "push_box_onto_book",
        "pushing box onto book",
        "train",
        "box",
        beside_book_layout("box"),
        onto_book_criterion("box"),
        onto_book_expert("box"),
    ),
    _task(
        "push_box_off_book",
        "pushing box off book",
        "train",
        "box",
        on_book_layout,
        off_book_criterion,
        off_book_expert,
    ),
    _task(
        "move_book_up",
        "moving book up",
        "train",
        "book",
        lone_layout("book"),
        lift_criterion("book"),
        lift_expert("book"),
    ),
    _task(
        "move_book_down",
        "moving book down",
        "train",
        "book",
        lone_layout("book", held=True),
        lower_criterion("book"),
        lower_expert("book"),
    ),
    _task(
        "move_box_away_from_box",
        "moving box away from box",
        "train",
        "box",
        two_boxes_layout(near=True),
        box_distance_criterion(True),
        box_distance_expert(True),
    ),
    _task(
        "move_box_closer_to_box",
        "moving box closer to box",
        "train",
        "box",
        two_boxes_layout(near=False),
        box_distance_criterion(False),
        box_distance_expert(False),
    ),
    _task(
        "drop_box_onto_book",
        "dropping box onto book",
        "train",
        "box",
        beside_book_layout("box", held=True),
        onto_book_criterion("box"),
        drop_onto_book_expert,
    ),
    _push("push_cup_left_to_right", "cup", "pushing cup from left to right", "right", 1, "train"),
    _push(
        "push_cup_right_to_left", "cup", "pushing cup from right to left", "right", -1, "heldout"
    ),
    _task(
        "push_cup_onto_book",
        "pushing cup onto book",
        "heldout",
        "cup",
        beside_book_layout("cup"),
        onto_book_criterion("cup"),
        onto_book_expert("cup"),
    ),
    _task(
        "move_box_up",
        "moving box up",
        "heldout",
        "box",
        lone_layout("box"),
        lift_criterion("box"),
        lift_expert("box"),
    ),
    _task(
        "move_box_down",
        "moving box down",
        "heldout",
        "box",
        lone_layout("box", held=True),
        lower_criterion("box"),
        lower_expert("box"),
    ),
    _push("move_book_away", "book", "moving book away from the camera", "away", 1, "heldout"),
)
TASKS: dict[str, TaskSpec] = {t.key: t for t in TASK_LIST}
TRAIN_TASKS = tuple(t.key for t in TASK_LIST if t.split == "train")
HELDOUT_TASKS = tuple(t.key for t in TASK_LIST if t.split == "heldout")


def get_task(name: str) -> TaskSpec:
    """A task by key or by instruction (case and spacing ignored)."""
    if name in TASKS:
        return TASKS[name]
    norm = " ".join(name.lower().split())
    for t in TASK_LIST:
        if t.instruction == norm:
            return t
    raise KeyError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
