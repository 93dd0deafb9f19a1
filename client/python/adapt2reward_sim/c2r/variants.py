"""Scene variants of the Concept2Robot-style tasks, deterministic per seed, as the paper's
visual-robustness tables (Section 4.5, supplement) have them:

- ``train``: the training camera, the standard objects.
- ``viewpoint``: another static camera (25-40 degrees round the table either way, higher or
  lower, nearer or farther, the look-at point moved by up to 3 cm).
- ``distractors``: two to four extra objects (boxes and cylinders in colours no task object
  has) on the table, clear of the task's objects.
- ``objects``: the task's objects changed: other colours and sizes.

Camera-relative labels ("from left to right", "away from the camera") follow the episode's own
camera: layouts, criteria and experts all take its ground axes.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import replace

import numpy as np

from .scene import STYLES, TRAIN_CAMERA, Camera, ObjectStyle, Placement

VARIANTS = ("train", "viewpoint", "distractors", "objects")


def _rng(variant: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([VARIANTS.index(variant) + 101, seed])


def camera_for(variant: str, seed: int) -> Camera:
    if variant != "viewpoint":
        return TRAIN_CAMERA
    rng = _rng(variant, seed)
    az = float(rng.uniform(25.0, 40.0)) * float(rng.choice([-1.0, 1.0]))
    el = float(rng.uniform(28.0, 55.0))
    dist = 0.62 * float(rng.uniform(0.9, 1.15))
    target = np.array(TRAIN_CAMERA.target) + np.array([*rng.uniform(-0.03, 0.03, 2), 0.0])
    return Camera.orbit(az, el, dist, tuple(target))


def styles_for(variant: str, seed: int) -> dict[str, ObjectStyle]:
    styles = dict(STYLES)
    if variant != "objects":
        return styles
    rng = _rng(variant, seed)
    out = {}
    for name, st in styles.items():
        h = float(rng.uniform(0, 1))
        rgb = colorsys.hsv_to_rgb(h, float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.35, 0.95)))
        if name == "book":
            sx, sy, sz = rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.4)
        elif st.shape == "cylinder":
            r = rng.uniform(0.85, 1.2)
            sx, sy, sz = r, r, rng.uniform(0.8, 1.3)
        else:
            s = rng.uniform(0.8, 1.3)
            sx, sy, sz = s, s, s
        size = (st.size[0] * sx, st.size[1] * sy, st.size[2] * sz)
        out[name] = replace(st, size=size, rgba=(*rgb, 1.0))
    return out


_DISTRACTOR_RGB = ((0.55, 0.2, 0.7), (1.0, 0.55, 0.1), (0.1, 0.75, 0.8), (0.5, 0.5, 0.5))


def distractors_for(variant: str, seed: int, objects: list[Placement]) -> list[Placement]:
    if variant != "distractors":
        return []
    rng = _rng(variant, seed)
    n = int(rng.integers(2, 5))
    out: list[Placement] = []
    taken = [np.array(o.xy) for o in objects]
    tries = 0
    while len(out) < n and tries < 200:
        tries += 1
        xy = np.array([rng.uniform(-0.22, 0.15), rng.uniform(-0.28, 0.28)])
        if any(np.linalg.norm(xy - t) < 0.13 for t in taken):
            continue
        k = len(out)
        rgb = _DISTRACTOR_RGB[k % len(_DISTRACTOR_RGB)]
        if rng.uniform() < 0.5:
            s = float(rng.uniform(0.015, 0.03))
            st = ObjectStyle("box", (s, s, s), (*rgb, 1.0), 0.3)
        else:
            r = float(rng.uniform(0.015, 0.03))
            st = ObjectStyle("cylinder", (r, r, float(rng.uniform(0.02, 0.05))), (*rgb, 1.0), 0.3)
        yaw = math.radians(float(rng.uniform(-45, 45)))
        out.append(Placement(f"distractor{k}", st, (float(xy[0]), float(xy[1])), yaw=yaw))
        taken.append(xy)
    return out
