"""Scoring collected episodes through a served model and the ROC-AUC of the scores, for the
tests of the committed models (``test_default_model.py``, ``test_joint_model.py``)."""

from __future__ import annotations

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.metaworld import sweep


def served_auc(
    address: str,
    instruction: str,
    data: EpisodeDataset,
    field: str = "reward",
    model_id: str | None = None,
    per_class: int = 8,
) -> float:
    """ROC-AUC of ``field`` of the server's scores of every episode of ``data`` (all frames
    sent) between its successes and failures; checks that the served model is trained (and is
    ``model_id``) and that ``data`` has ``per_class`` successes and failures."""
    with RewardClient(address) as c:
        info = c.info()
        assert info.adapter_trained
        if model_id is not None:
            assert info.model_id == model_id
        scores = c.score(instruction, [data.load_frames(r) for r in data.records])
    values = np.array([getattr(s, field) for s in scores], dtype=float)
    labels = np.array([r.success for r in data.records], dtype=bool)
    assert labels.sum() == per_class and (~labels).sum() == per_class
    return sweep.roc_auc(list(values[labels]), list(values[~labels]))
