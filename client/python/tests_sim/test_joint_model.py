"""The committed joint model (``models/adapt2reward-joint``: one model trained on MetaWorld's 4
target tasks and the 12 Concept2Robot-style training tasks, ``scripts/experiments/joint.sh``),
real backbones, through the real server, on fresh episodes of both domains that it never saw:
seeds unlike its training data's (0) and the held-out sets' (1 for C2R, 100-102 for MetaWorld),
in scene variants other than the training one. Its rewards must separate successes from
failures in both domains, including the C2R viewpoint and changed objects where the C2R-only
model is near chance (held-out AUC 0.38 and 0.75 there: README, one model for both domains)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.c2r import TASKS
from adapt2reward_sim.c2r import collect as c2r_collect
from adapt2reward_sim.metaworld.tasks import get_task

_CLIENT_TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(_CLIENT_TESTS))
from helpers import REPO_ROOT, ServerProcess, start_server, stop_server  # noqa: E402
from served import fresh_metaworld, served_auc  # noqa: E402

JOINT_MODEL = REPO_ROOT / "models" / "adapt2reward-joint"
MODEL_ID = "a2r-joint-112x84"

# (task, variant, minimum AUC of the success probability on 8 + 8 fresh episodes, seed 77).
# The episodes are seeded, so the figures are fixed; measured: 0.812, 1.000, 0.844, 1.000.
C2R_CASES = [
    ("push_box_left_to_right", "viewpoint", 0.75),
    ("push_cup_left_to_right", "objects", 0.9),
    ("move_box_away_from_box", "distractors", 0.75),
    ("move_book_up", "train", 0.9),
]
# (task, variant, minimum reward AUC on 8 + 8 fresh MetaWorld episodes, as the default's test).
MW_CASES = [
    ("move_faucet_handle", "test3", 0.85),
    ("push_cup_away", "test1", 0.85),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    s = start_server(JOINT_MODEL, tmp_path_factory.mktemp("joint-model"))
    yield s
    stop_server(s)


@pytest.mark.parametrize(("task", "variant", "minimum"), C2R_CASES)
def test_joint_model_separates_fresh_c2r_episodes(
    server: ServerProcess, tmp_path: Path, task: str, variant: str, minimum: float
) -> None:
    out = tmp_path / "c2r"
    args = ["--tasks", task, "--variants", variant, "--successes", "8", "--failures", "8"]
    assert c2r_collect.main([*args, "--seed", "77", "--out", str(out), "--workers", "2"]) == 0
    data = EpisodeDataset.open(out)
    a = served_auc(server.address, TASKS[task].instruction, data, "success_probability", MODEL_ID)
    print(f"{task} [{variant}]: AUC {a:.3f}")
    assert a >= minimum, f"{task} [{variant}]: AUC {a:.3f} < {minimum}"


@pytest.mark.parametrize(("task", "variant", "minimum"), MW_CASES)
def test_joint_model_separates_fresh_metaworld_episodes(
    server: ServerProcess, tmp_path: Path, task: str, variant: str, minimum: float
) -> None:
    data = fresh_metaworld(task, variant, tmp_path / "mw")
    a = served_auc(server.address, get_task(task).instruction, data, model_id=MODEL_ID)
    print(f"{task} [{variant}]: AUC {a:.3f}")
    assert a >= minimum, f"{task} [{variant}]: AUC {a:.3f} < {minimum}"
