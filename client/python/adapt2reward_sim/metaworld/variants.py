"""Scene variants: the training scene and the paper's three test scenes.

- ``train``: MetaWorld's own colours, the training camera, the nominal object placement.
- ``test1``: changed colours (table, floor, walls, robot arm, task objects).
- ``test2``: the colours of ``test1`` and a changed viewpoint.
- ``test3``: the colours and viewpoint of ``test2`` and a changed object arrangement (the task
  objects moved to another place on the table).

The variants are nested, as the paper's Test Env 1 ⊂ 2 ⊂ 3. Everything a variant changes is drawn
from ``numpy.random.default_rng([scene_seed, salt])``, so a (variant, scene_seed) pair is one
fixed scene; ``scene_seed=0`` is the default set of test scenes. The episode seed passed to
``reset`` is separate: it only jitters the initial state (see ``env.py``).
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

VariantName = Literal["train", "test1", "test2", "test3"]
VARIANTS: tuple[VariantName, ...] = ("train", "test1", "test2", "test3")

# Salts that separate the random streams of a variant's aspects.
_SALT_COLOURS = 1
_SALT_CAMERA = 2
_SALT_ARRANGEMENT = 3


@dataclass(frozen=True)
class CameraSpec:
    """A free MuJoCo camera (``mujoco.MjvCamera`` with ``mjCAMERA_FREE``).

    MuJoCo's convention: the camera looks at ``lookat`` from ``distance`` away; its viewing
    direction has azimuth ``azimuth`` (degrees, about +z, 0 = looking along +x) and elevation
    ``elevation`` (degrees, negative = looking down).
    """

    lookat: tuple[float, float, float] = (0.0, 0.7, 0.06)
    distance: float = 0.95
    azimuth: float = -145.0
    elevation: float = -40.0

    def forward_xy(self) -> np.ndarray:
        """Unit vector on the table plane pointing away from the camera."""
        az = math.radians(self.azimuth)
        return np.array([math.cos(az), math.sin(az)])

    def right_xy(self) -> np.ndarray:
        """Unit vector on the table plane pointing to the image's right."""
        az = math.radians(self.azimuth)
        return np.array([math.sin(az), -math.cos(az)])


TRAIN_CAMERA = CameraSpec()
"""The training viewpoint: across the table from the robot and to its side (the robot's base is
at the image's top left), looking down at 40°, so that the drawer's slide (toward the robot),
the faucet handle and the cup are all visible. (simulators.md's front view, azimuth -90, hides
the drawer's open part behind its case.)
Directions in task instructions ("left to right", "away from the camera") are defined on this
camera's axes (``right_xy``/``forward_xy``), in every variant."""


@dataclass(frozen=True)
class ColourScheme:
    """New colours for the scene's parts. ``None`` keeps MetaWorld's own colour.

    RGB values are in [0, 1]. Table, floor and wall colours multiply their textures (the
    wood/metal patterns stay, tinted); the arm and the task objects are recoloured outright.
    """

    table: tuple[float, float, float] | None = None
    floor: tuple[float, float, float] | None = None
    walls: tuple[float, float, float] | None = None
    arm: tuple[float, float, float] | None = None
    arm_secondary: tuple[float, float, float] | None = None
    objects: tuple[tuple[float, float, float], ...] = ()
    """Colours for the task objects' materials/geoms, assigned in order (cycled)."""


@dataclass(frozen=True)
class Arrangement:
    """A shift of the task objects on the table (metres, world x/y)."""

    shift_xy: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SceneVariant:
    """One scene: colours, camera and object arrangement."""

    name: VariantName
    scene_seed: int = 0
    colours: ColourScheme = field(default_factory=ColourScheme)
    camera: CameraSpec = TRAIN_CAMERA
    arrangement: Arrangement = field(default_factory=Arrangement)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, s, v)
    return (round(r, 4), round(g, 4), round(b, 4))


def random_colours(scene_seed: int) -> ColourScheme:
    """The colour scheme of ``scene_seed`` (test variants use seeds 0-2; training scenes of
    ``appearance.random_scene`` use seeds from 10,000 on)."""
    rng = np.random.default_rng([scene_seed, _SALT_COLOURS])
    # Hues are spread around the wheel from a random start so parts stay distinguishable, and
    # kept away from the training scene's dominant hues (red arm, brown wood, green drawer).
    base = float(rng.uniform(0.0, 1.0))
    hues = [(base + i / 7.0 + float(rng.uniform(-0.03, 0.03))) % 1.0 for i in range(7)]
    rng.shuffle(hues)

    def away_from(h: float, avoid: Sequence[float], margin: float = 0.08) -> float:
        for a in avoid:
            d = (h - a + 0.5) % 1.0 - 0.5
            if abs(d) < margin:
                h = a + math.copysign(margin, d if d != 0 else 1.0)
        return h % 1.0

    table = _hsv(away_from(hues[0], [0.07]), float(rng.uniform(0.45, 0.7)), 1.0)
    floor = _hsv(hues[1], float(rng.uniform(0.2, 0.4)), float(rng.uniform(0.7, 0.95)))
    walls = _hsv(hues[2], float(rng.uniform(0.3, 0.6)), float(rng.uniform(0.6, 0.9)))
    arm = _hsv(
        away_from(hues[3], [0.0]), float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.5, 0.8))
    )
    arm2 = _hsv(hues[3] + 0.5, float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.6, 0.9)))
    objects = tuple(
        _hsv(away_from(h, [0.33]), float(rng.uniform(0.5, 0.85)), float(rng.uniform(0.6, 0.95)))
        for h in hues[4:7]
    )
    return ColourScheme(
        table=table, floor=floor, walls=walls, arm=arm, arm_secondary=arm2, objects=objects
    )


def _random_camera(scene_seed: int) -> CameraSpec:
    rng = np.random.default_rng([scene_seed, _SALT_CAMERA])
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    d_az = sign * float(rng.uniform(20.0, 30.0))
    d_el = -float(rng.uniform(6.0, 12.0))
    lx, ly, lz = TRAIN_CAMERA.lookat
    return replace(
        TRAIN_CAMERA,
        azimuth=TRAIN_CAMERA.azimuth + d_az,
        elevation=TRAIN_CAMERA.elevation + d_el,
        distance=TRAIN_CAMERA.distance * float(rng.uniform(0.92, 1.05)),
        lookat=(
            lx + float(rng.uniform(-0.04, 0.04)),
            ly + float(rng.uniform(-0.04, 0.04)),
            lz,
        ),
    )


def _random_arrangement(scene_seed: int) -> Arrangement:
    rng = np.random.default_rng([scene_seed, _SALT_ARRANGEMENT])
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    dx = sign * float(rng.uniform(0.08, 0.12))
    dy = float(rng.uniform(-0.04, 0.04))
    return Arrangement(shift_xy=(round(dx, 4), round(dy, 4)))


def make_variant(name: VariantName | str, scene_seed: int = 0) -> SceneVariant:
    """The scene variant ``name`` (one of ``VARIANTS``) for ``scene_seed``."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; expected one of {VARIANTS}")
    if name == "train":
        return SceneVariant(name="train", scene_seed=scene_seed)
    colours = random_colours(scene_seed)
    camera = _random_camera(scene_seed) if name in ("test2", "test3") else TRAIN_CAMERA
    arrangement = _random_arrangement(scene_seed) if name == "test3" else Arrangement()
    return SceneVariant(
        name=name,  # type: ignore[arg-type]
        scene_seed=scene_seed,
        colours=colours,
        camera=camera,
        arrangement=arrangement,
    )
