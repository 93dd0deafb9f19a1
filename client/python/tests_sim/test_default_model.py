"""The committed default model (``models/adapt2reward-metaworld``, real backbones) on fresh
MetaWorld episodes it never saw: episodes collected here with seeds unlike those of training and
of the held-out set, in an unseen scene variant, scored through the real server. Its rewards must
separate successes from failures (ROC-AUC) and rank a scripted success above doing nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from adapt2reward_client import RewardClient
from adapt2reward_client.episodes import EpisodeDataset
from adapt2reward_sim.metaworld import sweep
from adapt2reward_sim.metaworld.tasks import get_task

_CLIENT_TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(_CLIENT_TESTS))
from helpers import DEFAULT_MODEL, ServerProcess, start_server, stop_server  # noqa: E402
from served import fresh_metaworld, served_auc  # noqa: E402

# (task, variant, minimum AUC on 8 + 8 fresh episodes; the offline tables report 48 per cell).
# The episodes are seeded, so the figures are fixed. Measured with the committed default (region
# tokens, one per patch (8x6), trained on randomised scenes and the training camera, then
# fine-tuned with the ranking loss on mined planner candidate sets) through the server in bf16 on
# 2026-12-16: 1.000, 0.953, 1.000 (the 8x6 model before the ranking fine-tune: 0.781, 0.969,
# 0.859); since its reward is the success probability (2026-12-17, f32 on an AVX2 machine):
# 1.000, 0.984, 1.000; scored at views 1 and 0.7 (2026-12-24, f32, AVX2): 0.969, 1.000, 1.000.
# The drawer's floor of 0.75 at a new viewpoint: README, Results.
CASES = [
    ("close_drawer", "test2", 0.75),
    ("push_cup_away", "test1", 0.9),
    ("move_faucet_handle", "test3", 0.8),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    s = start_server(DEFAULT_MODEL, tmp_path_factory.mktemp("default-model"))
    yield s
    stop_server(s)


@pytest.mark.parametrize(("task", "variant", "minimum"), CASES)
def test_committed_model_separates_fresh_successes_and_failures(
    server: ServerProcess, tmp_path: Path, task: str, variant: str, minimum: float
) -> None:
    data = fresh_metaworld(task, variant, tmp_path / "episodes")
    a = served_auc(server.address, get_task(task).instruction, data)
    print(f"{task} [{variant}]: AUC {a:.3f}")
    assert a >= minimum, f"{task} [{variant}]: AUC {a:.3f} < {minimum}"


# (task, sweep cell, minimum AUC on 8 + 8 fresh episodes from cameras far from the training
# one, where the paper-protocol model (models/adapt2reward-metaworld-paper) fails: its sweep AUCs
# there are 0.62, 0.20, 0.20 and 0.14; the committed default's on these fresh episodes (bf16,
# 2026-12-16): 0.984, 0.703, 0.953 and 0.969 (the 8x6 model before the ranking fine-tune: 0.969,
# 0.891, 1.000 and 0.875: the fine-tune costs the drawer at -90 degrees, as in the sweep); with
# the success probability as its reward (2026-12-17, f32, AVX2): 0.969, 0.750, 0.859 and 1.000
# (the faucet at +120 degrees is the one cell it costs here; over the sweep's 29 cells the rule
# raises the faucet's mean, README, Results); at views 1 and 0.7 (2026-12-24, f32, AVX2): 0.922,
# 0.703, 1.000 and 1.000.
# The held-out azimuth band (+60°) was in no training scene.
# Seed base 7000: episodes unlike the sweep's (1000) and the training data's.
CAMERA_CASES = [
    ("close_drawer", "cam_azp060_elm040", 0.9),
    ("close_drawer", "cam_azm090_elm040", 0.65),
    ("move_faucet_handle", "cam_azp120_elm015", 0.8),
    ("move_faucet_handle", "cam_azm090_elm015", 0.8),
]


@pytest.mark.parametrize(("task", "cell", "minimum"), CAMERA_CASES)
def test_committed_model_generalises_to_unseen_cameras(
    server: ServerProcess, tmp_path: Path, task: str, cell: str, minimum: float
) -> None:
    out = tmp_path / "sweep"
    argv = ["collect", "--out", str(out), "--tasks", task, "--cells", cell, "--per-class", "8"]
    assert sweep.main([*argv, "--workers", "2", "--seed-base", "7000"]) == 0
    data = EpisodeDataset.open(out)
    recs = list(data.records)
    assert sum(r.success for r in recs) == 8 and sum(not r.success for r in recs) == 8
    with RewardClient(server.address) as c:
        rule = sweep.rule_name(c.info())
        pick = [sweep.STORED_FRAMES.index(f) for f in sweep.RULE_FRAMES[rule]]
        scores = c.score(get_task(task).instruction, [data.load_frames(r)[pick] for r in recs])
    pos = [s.reward for s, r in zip(scores, recs, strict=True) if r.success]
    neg = [s.reward for s, r in zip(scores, recs, strict=True) if not r.success]
    a = sweep.roc_auc(pos, neg)
    print(f"{task} [{cell}]: AUC {a:.3f}")
    assert a >= minimum, f"{task} [{cell}]: AUC {a:.3f} < {minimum}"


def test_committed_model_ranks_the_planners_drawer_candidates(
    server: ServerProcess, tmp_path: Path
) -> None:
    """A plan executes the best-scored of its candidates, so the reward must rank a planner's own
    candidate set (32 uniform proposals from one start state, as ``metaworld.evaluate`` plans)
    the right way round. The 8x6 region-token model before the ranking fine-tune ranked these two
    drawer sets backwards (AUC within the set 0.295 and 0.304, both top-1 failed); the committed
    default (fine-tuned with the ranking loss on mined sets) got 0.710 and 0.656, both top-1
    successes (bf16, 2026-12-16, docs/results/ranking/); at views 1 and 0.7 0.826 and 0.713,
    both top-1 successes (f32, AVX2, 2026-12-24)."""
    out = tmp_path / "ranking"
    cmd = [sys.executable, "-m", "adapt2reward_sim.metaworld.ranking", "--addr", server.address]
    cmd += ["--tasks", "close_drawer", "--variants", "test1", "--seeds", "0", "--trials", "2"]
    cmd += ["--out", str(out)]
    cwd = Path(__file__).resolve().parents[1]
    subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True, timeout=900)
    sets = [json.loads(x) for x in (out / "sets.jsonl").read_text().splitlines()]
    assert len(sets) == 2
    aucs, top1 = [], []
    for s in sets:
        pos = [r for r, ok in zip(s["rewards"], s["success"], strict=True) if ok]
        neg = [r for r, ok in zip(s["rewards"], s["success"], strict=True) if not ok]
        assert pos and neg, "the set has both outcomes"
        aucs.append(sweep.roc_auc(pos, neg))
        top1.append(s["success"][max(range(len(s["rewards"])), key=s["rewards"].__getitem__)])
    print(f"drawer sets: AUC within {aucs}, top-1 {top1}")
    assert sum(aucs) / len(aucs) >= 0.55, f"AUC within the drawer sets {aucs}"
    assert any(top1), f"no set's best-scored candidate closed the drawer: {aucs}"
