"""Tests of ``adapt2reward_sim`` on the real simulator (MetaWorld 3.1.1, MuJoCo 3.3.0).

Run with the simulator requirements installed (requirements-sim.txt; scripts/test.sh does):
``python -m pytest client/python/tests_sim``.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

# Headless rendering; has to happen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

_CLIENT_DIR = Path(__file__).resolve().parents[1]
if str(_CLIENT_DIR) not in sys.path:
    sys.path.insert(0, str(_CLIENT_DIR))

_MISSING = [m for m in ("metaworld", "mujoco", "PIL") if importlib.util.find_spec(m) is None]
if _MISSING:
    # A test that needs what the environment lacks is an install defect: fail, never skip.
    raise pytest.UsageError(
        f"tests_sim needs {', '.join(_MISSING)}: pip install -r client/python/requirements-sim.txt"
    )
