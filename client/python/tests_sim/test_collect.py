"""Robot data collection on the real simulator: balanced, labelled by the ground truth,
resumable, readable by the dataset reader."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from adapt2reward_client.episodes import EpisodeDataset, frames_sha256

_CLIENT_TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(_CLIENT_TESTS))
from helpers import find_binary  # noqa: E402


def _collect(
    out: Path, successes: int, failures: int, *extra: str
) -> subprocess.CompletedProcess[str]:
    cmd = [
        sys.executable,
        "-m",
        "adapt2reward_sim.metaworld.collect",
        "--task",
        "close_drawer",
        "--variant",
        "train",
        "--successes",
        str(successes),
        "--failures",
        str(failures),
        "--workers",
        "2",
        "--out",
        str(out),
        *extra,
    ]
    cwd = Path(__file__).resolve().parents[1]
    return subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True, timeout=600)


def test_collect_is_balanced_labelled_and_resumable(tmp_path: Path) -> None:
    out = tmp_path / "data"
    _collect(out, 2, 2)
    ds = EpisodeDataset.open(out)
    recs = list(ds.records)
    assert sum(r.success for r in recs) == 2 and sum(not r.success for r in recs) == 2
    for r in recs:
        assert r.frames == 60 and (r.height, r.width) == (120, 180)
        assert r.instruction == "closing drawer"
        # The label is the criterion's verdict on the episode.
        assert r.metadata["criterion"]
        assert ds.load_frames(r).shape == (60, 120, 180, 3)
    # Resume with larger quotas: the first episodes stay, new ones are added.
    _collect(out, 3, 3)
    recs2 = list(EpisodeDataset.open(out).records)
    assert len(recs2) == 6
    assert [r.id for r in recs2[:4]] == [r.id for r in recs]
    # The Rust loader reads the collected dataset: the same frames, byte for byte.
    out_rs = subprocess.run(
        [str(find_binary("a2r")), "dataset", "checksum", str(out)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    rust = {
        (j := json.loads(line))["id"]: j["sha256"] for line in out_rs.splitlines() if line.strip()
    }
    ds2 = EpisodeDataset.open(out)
    assert rust == {r.id: frames_sha256(ds2.load_frames(r)) for r in ds2.records}


def test_planner_kind_replays_what_the_planner_proposes(tmp_path: Path) -> None:
    """``--kinds planner`` episodes are an independent uniform action per frame, as the
    visual-MPC planner proposes; labelled by the criterion like every other kind."""
    out = tmp_path / "data"
    _collect(out, 1, 2, "--kinds", "planner")
    recs = list(EpisodeDataset.open(out).records)
    assert sum(r.success for r in recs) == 1 and sum(not r.success for r in recs) == 2
    assert {r.metadata["generator"] for r in recs} == {"planner"}
    assert {r.source for r in recs} == {"random"}
    assert all(r.metadata["criterion"] for r in recs)
    # An unknown kind is refused with the known ones named.
    cmd = [sys.executable, "-m", "adapt2reward_sim.metaworld.collect", "--task", "close_drawer"]
    bad = subprocess.run(
        [*cmd, "--out", str(tmp_path / "bad"), "--kinds", "flailing"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and "unknown kinds ['flailing']" in bad.stderr
