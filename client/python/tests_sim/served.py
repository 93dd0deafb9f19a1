"""Fresh MetaWorld episodes, scoring collected episodes through a served model and the ROC-AUC
of the scores, for the tests of the committed models (``test_default_model.py``,
``test_joint_model.py``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.metaworld import collect, sweep


def fresh_metaworld(task: str, variant: str, out: Path) -> EpisodeDataset:
    """8 successes + 8 failures of ``task`` in ``variant`` that no model saw: scene seed 7 and
    attempt seed 900 (training used 0, the held-out set 100-102), one frame per segment."""
    args = ["--task", task, "--variant", variant, "--scene-seed", "7", "--seed", "900"]
    args += ["--successes", "8", "--failures", "8", "--frames-per-segment", "1"]
    assert collect.main([*args, "--out", str(out), "--workers", "2"]) == 0
    return EpisodeDataset.open(out)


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
