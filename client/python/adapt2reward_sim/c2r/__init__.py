"""Concept2Robot-style tabletop tasks in PyBullet (paper Section 4.5) and the DDPG + CEM
reinforcement-learning client that learns them from the reward service.

Example::

    from adapt2reward_sim.c2r import C2REnv

    env = C2REnv("push_box_left_to_right", "viewpoint")
    episode = env.run_expert(seed=0, render=range(1, 50))   # 49 frames of (120, 160, 3) uint8
    print(episode.success, episode.outcome.values)
"""

from __future__ import annotations

from adapt2reward_sim.c2r.env import FRAMES, C2REnv, Episode
from adapt2reward_sim.c2r.tasks import HELDOUT_TASKS, TASKS, TRAIN_TASKS, TaskSpec, get_task
from adapt2reward_sim.c2r.variants import VARIANTS

__all__ = [
    "FRAMES",
    "HELDOUT_TASKS",
    "TASKS",
    "TRAIN_TASKS",
    "VARIANTS",
    "C2REnv",
    "Episode",
    "TaskSpec",
    "get_task",
]
