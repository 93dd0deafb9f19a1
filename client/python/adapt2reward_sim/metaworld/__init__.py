"""The paper's MetaWorld tasks on MetaWorld 3.1.1 (MuJoCo 3.3.0).

Importing this package sets ``MUJOCO_GL=egl`` when it is unset (headless rendering); it has to
be set before ``mujoco`` is first imported, so import this package before ``mujoco``,
``gymnasium`` or ``metaworld``, or set the variable yourself (``egl`` or ``osmesa``).

Example::

    from adapt2reward_sim.metaworld import MetaWorldTaskEnv

    env = MetaWorldTaskEnv("close_drawer", "test2")
    episode = env.run_expert(seed=0)          # 61 frames of (120, 180, 3) uint8
    print(episode.success, episode.result.values)
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from adapt2reward_sim.metaworld.env import (
    Episode,
    MetaWorldTaskEnv,
    SimState,
)
from adapt2reward_sim.metaworld.tasks import (
    SOURCE_TASKS,
    TARGET_TASKS,
    TASKS,
    TaskSpec,
    get_task,
)
from adapt2reward_sim.metaworld.variants import VARIANTS, SceneVariant, make_variant

__all__ = [
    "SOURCE_TASKS",
    "TARGET_TASKS",
    "TASKS",
    "VARIANTS",
    "Episode",
    "MetaWorldTaskEnv",
    "SceneVariant",
    "SimState",
    "TaskSpec",
    "get_task",
    "make_variant",
]
