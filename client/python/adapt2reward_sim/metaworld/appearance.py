"""Randomised scenes for training a viewpoint- and appearance-robust reward, and the pieces the
camera sweep shares with it: lighting, camera-relative task directions, the held-out band.

- ``Lighting``: a change of MuJoCo's lights (scene lights' diffuse scale and tint, headlight
  ambient/diffuse). ``Lighting()`` keeps the scene's own lights.
- ``oriented_task(task, camera)``: the task whose directions ("left to right", "away from the
  camera") follow ``camera``'s axes, so a label always means what the instruction says in the
  image. For ``TRAIN_CAMERA`` it is the task itself.
- ``random_scene(seed)``: one training scene drawn from the randomised distribution: a camera
  anywhere in the sweep's range (azimuth offsets ±120° from the training camera, elevation
  -15° to -65°, distance 0.8-1.8 m, look-at jitter) **except the held-out azimuth band**
  ``HELDOUT_AZIMUTH_BAND``, colours from ``variants``' generator with scene seeds ≥
  ``TRAIN_COLOUR_SEED_BASE`` (the test variants' schemes, seeds 0-2, are never drawn), random
  lighting and a random object shift on the table. The sweep (``sweep.py``) measures every
  camera, the held-out band included, on fresh episodes. ``random_scene(seed, margin)`` draws
  the camera from a range widened by ``CameraMargin`` (the band still excluded), so that the
  sweep's outermost cells (±120°, -15°, -65°, 0.8 m, 1.8 m) lie inside the training
  distribution rather than on its edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from adapt2reward_sim.metaworld.tasks import (
    CupMoved,
    CupPokeExpert,
    CupPushExpert,
    TaskSpec,
)
from adapt2reward_sim.metaworld.variants import (
    TRAIN_CAMERA,
    Arrangement,
    CameraSpec,
    ColourScheme,
    SceneVariant,
    random_colours,
)

HELDOUT_AZIMUTH_BAND: tuple[float, float] = (40.0, 80.0)
"""Azimuth offsets (degrees from the training camera) never drawn for training scenes."""
AZIMUTH_RANGE: tuple[float, float] = (-120.0, 120.0)
ELEVATION_RANGE: tuple[float, float] = (-65.0, -15.0)
DISTANCE_RANGE: tuple[float, float] = (0.8, 1.8)
LOOKAT_JITTER = 0.05
ELEVATION_LIMITS: tuple[float, float] = (-80.0, -5.0)
"""How far a widened elevation range may go: near top-down and near level with the table."""
DISTANCE_FLOOR = 0.3
"""The nearest a widened distance range may go (metres from the look-at point)."""
TRAIN_COLOUR_SEED_BASE = 10_000
"""Training colour schemes use scene seeds from here on; the test variants use 0, 1, 2."""
SHIFT_RANGE: tuple[float, float] = (0.10, 0.04)
"""Largest object shift on the table in training scenes (world x, y; metres)."""


@dataclass(frozen=True)
class Lighting:
    """A change of the scene's lights. ``scale`` multiplies the scene lights' diffuse colour,
    ``tint`` multiplies it per channel, ``headlight`` sets the headlight's ambient and diffuse
    level (``None``: unchanged)."""

    scale: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    headlight: float | None = None

    def is_default(self) -> bool:
        return self == Lighting()


NAMED_LIGHTINGS: dict[str, Lighting] = {
    "dim": Lighting(scale=0.45, headlight=0.18),
    "bright": Lighting(scale=1.9, headlight=0.65),
    "warm": Lighting(scale=1.2, tint=(1.0, 0.78, 0.55), headlight=0.35),
}
"""The sweep's lighting changes (the training distribution draws levels around these)."""


def camera_at(
    azimuth_offset: float,
    elevation: float,
    distance: float,
    lookat_jitter: tuple[float, float] = (0.0, 0.0),
) -> CameraSpec:
    """A camera ``azimuth_offset`` degrees around the table from the training camera."""
    lx, ly, lz = TRAIN_CAMERA.lookat
    return CameraSpec(
        lookat=(round(lx + lookat_jitter[0], 4), round(ly + lookat_jitter[1], 4), lz),
        distance=round(distance, 4),
        azimuth=round(TRAIN_CAMERA.azimuth + azimuth_offset, 4),
        elevation=round(elevation, 4),
    )


def azimuth_offset(camera: CameraSpec) -> float:
    """The camera's azimuth offset from the training camera, in (-180, 180]."""
    d = (camera.azimuth - TRAIN_CAMERA.azimuth + 180.0) % 360.0 - 180.0
    return 180.0 if d == -180.0 else d


def in_heldout_band(camera: CameraSpec) -> bool:
    lo, hi = HELDOUT_AZIMUTH_BAND
    return lo <= azimuth_offset(camera) <= hi


def _rotate(v: tuple[float, float], degrees: float) -> tuple[float, float]:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return (round(c * v[0] - s * v[1], 6), round(s * v[0] + c * v[1], 6))


def oriented_task(task: TaskSpec, camera: CameraSpec) -> TaskSpec:
    """``task`` with its table directions rotated from the training camera's axes to
    ``camera``'s (the cup tasks; drawer and faucet have no direction)."""
    rot = azimuth_offset(camera)
    if abs(rot) < 1e-9:
        return task
    crit, expert = task.criterion, task.expert
    if isinstance(crit, CupMoved):
        crit = replace(crit, direction=_rotate(crit.direction, rot))
    if isinstance(expert, CupPushExpert | CupPokeExpert):
        expert = replace(expert, direction=_rotate(expert.direction, rot))
    return replace(task, criterion=crit, expert=expert)


@dataclass(frozen=True)
class CameraMargin:
    """How far beyond the sweep's range training cameras may be drawn: degrees of azimuth on
    each side (up to ±180°), degrees of elevation on each side (within ``ELEVATION_LIMITS``),
    metres of distance on each side. ``CameraMargin()`` is the sweep's range itself."""

    azimuth: float = 0.0
    elevation: float = 0.0
    distance: float = 0.0

    @staticmethod
    def parse(text: str) -> CameraMargin:
        """``"AZ,EL,DIST"``, e.g. ``"20,10,0.1"``."""
        parts = [float(v) for v in text.split(",")]
        if len(parts) != 3 or any(v < 0 or not math.isfinite(v) for v in parts):
            raise ValueError(f"camera margin {text!r}: want three non-negative numbers AZ,EL,DIST")
        return CameraMargin(*parts)

    def ranges(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """The (azimuth, elevation, distance) ranges widened by this margin."""
        (alo, ahi), (elo, ehi), (dlo, dhi) = AZIMUTH_RANGE, ELEVATION_RANGE, DISTANCE_RANGE
        lim_lo, lim_hi = ELEVATION_LIMITS
        return (
            (max(alo - self.azimuth, -180.0), min(ahi + self.azimuth, 180.0)),
            (max(elo - self.elevation, lim_lo), min(ehi + self.elevation, lim_hi)),
            (max(dlo - self.distance, DISTANCE_FLOOR), dhi + self.distance),
        )


def in_sweep_range(azimuth_offset: float, elevation: float, distance: float) -> bool:
    """Whether a camera (its azimuth offset, elevation, distance) lies within the sweep's range,
    ends included."""
    eps = 1e-6
    return all(
        lo - eps <= v <= hi + eps
        for v, (lo, hi) in (
            (azimuth_offset, AZIMUTH_RANGE),
            (elevation, ELEVATION_RANGE),
            (distance, DISTANCE_RANGE),
        )
    )


def random_camera(rng: np.random.Generator, margin: CameraMargin | None = None) -> CameraSpec:
    """A camera from the training distribution (outside the held-out band), its range widened
    by ``margin``."""
    (lo, hi), elevations, distances = (margin or CameraMargin()).ranges()
    blo, bhi = HELDOUT_AZIMUTH_BAND
    width = (hi - lo) - (bhi - blo)
    u = float(rng.uniform(0.0, width))
    az = lo + u if lo + u < blo else bhi + (u - (blo - lo))
    return camera_at(
        az,
        float(rng.uniform(*elevations)),
        float(rng.uniform(*distances)),
        (
            float(rng.uniform(-LOOKAT_JITTER, LOOKAT_JITTER)),
            float(rng.uniform(-LOOKAT_JITTER, LOOKAT_JITTER)),
        ),
    )


def random_lighting(rng: np.random.Generator) -> Lighting:
    if rng.uniform() < 0.25:
        return Lighting()
    tint = tuple(float(v) for v in rng.uniform(0.7, 1.0, 3))
    return Lighting(
        scale=float(np.exp(rng.uniform(math.log(0.4), math.log(2.0)))),
        tint=(round(tint[0], 3), round(tint[1], 3), round(tint[2], 3)),
        headlight=round(float(rng.uniform(0.15, 0.7)), 3),
    )


@dataclass(frozen=True)
class RandomScene:
    """A training scene: the variant (camera, colours, arrangement) and its lighting."""

    variant: SceneVariant
    lighting: Lighting
    colour_seed: int | None

    def describe(self) -> dict[str, object]:
        cam = self.variant.camera
        return {
            "azimuth_offset": round(azimuth_offset(cam), 3),
            "elevation": cam.elevation,
            "distance": cam.distance,
            "lookat": list(cam.lookat),
            "colour_seed": self.colour_seed,
            "lighting": {
                "scale": self.lighting.scale,
                "tint": list(self.lighting.tint),
                "headlight": self.lighting.headlight,
            },
            "shift_xy": list(self.variant.arrangement.shift_xy),
        }


def random_scene(seed: int, margin: CameraMargin | None = None) -> RandomScene:
    """The randomised training scene of attempt seed ``seed`` (deterministic), its camera
    range widened by ``margin`` (None: the sweep's range)."""
    rng = np.random.default_rng([int(seed), 0x5CE])
    camera = random_camera(rng, margin)
    colour_seed: int | None = None
    colours = ColourScheme()
    if rng.uniform() < 0.8:
        colour_seed = TRAIN_COLOUR_SEED_BASE + int(rng.integers(0, 1_000_000))
        colours = random_colours(colour_seed)
    shift = Arrangement()
    if rng.uniform() < 0.6:
        sx, sy = SHIFT_RANGE
        shift = Arrangement(
            shift_xy=(round(float(rng.uniform(-sx, sx)), 4), round(float(rng.uniform(-sy, sy)), 4))
        )
    variant = SceneVariant(
        name="randomized",  # type: ignore[arg-type]
        scene_seed=int(seed),
        colours=colours,
        camera=camera,
        arrangement=shift,
    )
    return RandomScene(variant, random_lighting(rng), colour_seed)
