"""The robot-episode format: Python round trips, and Python <-> Rust (``a2r dataset``) agreement.

The cross-language tests run ``<repo>/target/release/a2r`` (or ``$A2R_BIN_DIR/a2r``) and fail if
it is missing: build it with ``cargo build --release --workspace``.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import find_binary
from PIL import Image

from adapt2reward_client.episodes import (
    INDEX_FILE,
    SOURCE_NEAR_SUCCESS,
    SOURCE_RANDOM,
    SOURCE_SCRIPTED,
    EpisodeDataset,
    EpisodeFormatError,
    EpisodeRecord,
    EpisodeWriter,
    frames_sha256,
    merge_datasets,
    normalize_task,
)


def run_a2r(*args: str) -> subprocess.CompletedProcess[str]:
    a2r = find_binary("a2r")
    cmd = [str(a2r), *args]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        pytest.fail(
            f"{' '.join(cmd)} failed with {result.returncode}:\n{result.stdout}\n{result.stderr}",
            pytrace=False,
        )
    return result


def rust_checksums(directory: Path) -> dict[str, dict[str, object]]:
    lines = run_a2r("dataset", "checksum", str(directory)).stdout.splitlines()
    rows = [json.loads(line) for line in lines if line.strip()]
    return {row["id"]: row for row in rows}


def random_frames(rng: np.random.Generator, t: int, h: int, w: int) -> np.ndarray:
    return rng.integers(0, 256, size=(t, h, w, 3), dtype=np.uint8)


def write_sample(root: Path, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Four episodes of different shapes, sources, variants and metadata."""
    specs = [
        ("drawer-0", "closing drawer", True, SOURCE_SCRIPTED, "train", (6, 12, 18)),
        ("drawer-1", "closing drawer", False, SOURCE_NEAR_SUCCESS, "test1", (3, 5, 7)),
        ("cup.2", "pushing cup from left to right", False, SOURCE_RANDOM, "train", (1, 1, 1)),
        ("cup_3", "pushing cup from left to right", True, "sac", "test2", (60, 4, 6)),
    ]
    written: dict[str, np.ndarray] = {}
    with EpisodeWriter.create(root) as writer:
        for i, (eid, task, success, source, variant, shape) in enumerate(specs):
            frames = random_frames(rng, *shape)
            writer.write(
                eid,
                frames,
                instruction=task,
                success=success,
                source=source,
                variant=variant,
                seed=2**64 - 1 - i,
                metadata={"noise": 0.03 * i, "tags": ["a", "é"], "nested": {"k": None}},
            )
            written[eid] = frames
    return written


def test_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    written = write_sample(tmp_path, rng)
    ds = EpisodeDataset.open(tmp_path)
    assert [r.id for r in ds] == list(written)
    for record in ds.records:
        frames = ds.load_frames(record)
        assert frames.dtype == np.uint8
        assert frames.shape == (record.frames, record.height, record.width, 3)
        np.testing.assert_array_equal(frames, written[record.id])
        assert frames_sha256(frames) == frames_sha256(written[record.id])
    first = ds.get("drawer-0")
    assert first is not None
    assert first.seed == 2**64 - 1
    assert first.metadata == {"noise": 0.0, "tags": ["a", "é"], "nested": {"k": None}}
    assert first.path == "frames/drawer-0.png"
    np.testing.assert_array_equal(ds.load_frames("cup_3"), written["cup_3"])
    assert not list((tmp_path / "frames").glob(".*.tmp"))


def test_files_follow_the_format(tmp_path: Path, rng: np.random.Generator) -> None:
    written = write_sample(tmp_path, rng)
    lines = (tmp_path / INDEX_FILE).read_text(encoding="utf-8").splitlines()
    assert len(lines) == len(written)
    obj = json.loads(lines[0])
    assert list(obj) == [
        "id",
        "instruction",
        "success",
        "source",
        "variant",
        "seed",
        "frames",
        "height",
        "width",
        "path",
        "metadata",
    ]
    # A plain 8-bit RGB filmstrip, W wide and T*H high, frame i at rows i*H..(i+1)*H.
    with Image.open(tmp_path / "frames" / "drawer-0.png") as image:
        assert image.format == "PNG"
        assert image.mode == "RGB"
        assert image.size == (18, 6 * 12)
        strip = np.asarray(image)
    np.testing.assert_array_equal(strip[2 * 12 : 3 * 12], written["drawer-0"][2])


def test_filters(tmp_path: Path, rng: np.random.Generator) -> None:
    write_sample(tmp_path, rng)
    ds = EpisodeDataset.open(tmp_path)
    assert [r.id for r in ds.by_instruction("Closing  DRAWER")] == ["drawer-0", "drawer-1"]
    assert [r.id for r in ds.by_variant("train")] == ["drawer-0", "cup.2"]
    assert [r.id for r in ds.by_source("sac")] == ["cup_3"]
    assert [r.id for r in ds.successes()] == ["drawer-0", "cup_3"]
    assert len(ds.failures()) == 2
    assert ds.variants() == ["test1", "test2", "train"]
    assert ds.instructions() == ["closing drawer", "pushing cup from left to right"]
    assert normalize_task("  Pushing\tCup ") == "pushing cup"
    assert "cup.2" in ds
    ds.check_files()


def test_append_resumes_and_drops_a_torn_line(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = random_frames(rng, 2, 3, 4)
    with EpisodeWriter.create(tmp_path) as writer:
        writer.write("e0", frames, instruction="closing drawer", success=True)
        writer.write("e1", frames, instruction="closing drawer", success=False)
    with pytest.raises(FileExistsError, match="append"):
        EpisodeWriter.create(tmp_path)
    index = tmp_path / INDEX_FILE
    with index.open("ab") as f:
        f.write(b'{"id":"e2","instru')
    with pytest.raises(EpisodeFormatError, match=r"line 3.*torn"):
        EpisodeDataset.open(tmp_path)
    with pytest.warns(UserWarning, match="torn"), EpisodeWriter.append(tmp_path) as writer:
        assert writer.contains("e0") and "e1" in writer and not writer.contains("e2")
        assert len(writer) == 2
        writer.write("e2", frames, instruction="closing drawer", success=False)
        with pytest.raises(ValueError, match="already written"):
            writer.write("e2", frames, instruction="closing drawer", success=False)
    assert [r.id for r in EpisodeDataset.open(tmp_path)] == ["e0", "e1", "e2"]
    # A complete but unterminated last line is kept (and terminated).
    index.write_text(index.read_text().rstrip("\n"))
    with EpisodeWriter.append(tmp_path) as writer:
        assert len(writer) == 3
    assert index.read_text().endswith("}\n")
    with EpisodeWriter.append(tmp_path / "fresh") as writer:
        assert len(writer) == 0


def _line(eid: str, **changes: object) -> str:
    obj: dict[str, object] = {
        "id": eid,
        "instruction": "closing drawer",
        "success": True,
        "source": "random",
        "variant": "train",
        "seed": 1,
        "frames": 2,
        "height": 2,
        "width": 2,
        "path": f"frames/{eid}.png",
    }
    obj.update(changes)
    return json.dumps(obj)


def test_bad_index_errors_name_file_and_line(tmp_path: Path) -> None:
    index = tmp_path / INDEX_FILE
    index.write_text(f"{_line('a')}\n\n{{not json\n")
    with pytest.raises(EpisodeFormatError, match=r"episodes\.jsonl: line 3: invalid JSON"):
        EpisodeDataset.open(tmp_path)
    index.write_text(f"{_line('a')}\n{_line('b')}\n{_line('a')}\n")
    with pytest.raises(EpisodeFormatError, match=r"line 3: duplicate .*first on line 1"):
        EpisodeDataset.open(tmp_path)
    cases = {
        "success": {"success": 1},
        "relative": {"path": "../a.png"},
        "frames": {"frames": 0},
        "seed": {"seed": -1},
        "episode id": {"id": "a b"},
        "metadata": {"metadata": []},
    }
    for message, change in cases.items():
        index.write_text(_line("a", **change) + "\n")
        with pytest.raises(EpisodeFormatError, match=rf"line 1: .*{message}"):
            EpisodeDataset.open(tmp_path)
    index.write_text(_line("a", extra="ignored") + "\n")
    assert EpisodeDataset.open(tmp_path).records[0].metadata == {}
    with pytest.raises(FileNotFoundError):
        EpisodeDataset.open(tmp_path / "nowhere")


def test_frames_file_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = random_frames(rng, 3, 4, 5)
    with EpisodeWriter.create(tmp_path) as writer:
        writer.write("gone", frames, instruction="closing drawer", success=True)
        writer.write("odd", frames, instruction="closing drawer", success=True)
    (tmp_path / "frames" / "gone.png").unlink()
    ds = EpisodeDataset.open(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"gone\.png"):
        ds.load_frames("gone")
    with pytest.raises(FileNotFoundError, match=r"gone\.png"):
        ds.check_files()
    Image.new("RGBA", (5, 12)).save(tmp_path / "frames" / "odd.png")
    with pytest.raises(EpisodeFormatError, match=r"odd\.png.*8-bit RGB"):
        ds.load_frames("odd")
    Image.new("RGB", (5, 11)).save(tmp_path / "frames" / "odd.png")
    with pytest.raises(EpisodeFormatError, match="5x11"):
        ds.load_frames("odd")
    with pytest.raises(KeyError):
        ds.load_frames("nope")


def test_writer_rejects_bad_input(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = random_frames(rng, 2, 2, 2)
    with EpisodeWriter.create(tmp_path) as writer:
        for bad in ["", "../x", "a/b", ".hidden", "sp ace", "x" * 201, "é"]:
            with pytest.raises(ValueError, match="episode id"):
                writer.write(bad, frames, instruction="closing drawer", success=True)
        with pytest.raises(TypeError, match="uint8"):
            writer.write("f", frames.astype(np.float32), instruction="x", success=True)
        with pytest.raises(ValueError, match="shape"):
            writer.write("f", frames[..., :2], instruction="x", success=True)
        with pytest.raises(ValueError, match="instruction"):
            writer.write("f", frames, instruction=" ", success=True)
        with pytest.raises(ValueError, match="seed"):
            writer.write("f", frames, instruction="x", success=True, seed=2**64)
        with pytest.raises(ValueError):
            writer.write("f", frames, instruction="x", success=True, metadata={"v": float("nan")})
        assert len(writer) == 0
    assert (tmp_path / INDEX_FILE).read_text() == ""
    assert not list((tmp_path / "frames").iterdir())


def test_large_filmstrip_passes_pillow_bomb_check(
    tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 50)
    frames = random_frames(rng, 10, 4, 5)  # 200 pixels: beyond twice the limit
    with EpisodeWriter.create(tmp_path) as writer:
        writer.write("big", frames, instruction="closing drawer", success=True)
    np.testing.assert_array_equal(EpisodeDataset.open(tmp_path).load_frames("big"), frames)
    assert Image.MAX_IMAGE_PIXELS == 50


def test_record_json_round_trip() -> None:
    record = EpisodeRecord(
        id="x",
        instruction="opening drawer",
        success=False,
        source="random",
        variant="test3",
        seed=7,
        frames=4,
        height=8,
        width=9,
        path="frames/x.png",
        metadata={"a": 1},
    )
    assert EpisodeRecord.from_json(json.loads(record.to_line())) == record


# ---- Python <-> Rust -------------------------------------------------------------------------


def test_rust_reads_python_dataset(tmp_path: Path, rng: np.random.Generator) -> None:
    """Python writes; `a2r dataset checksum` decodes every PNG to the same raw bytes."""
    written = write_sample(tmp_path, rng)
    rows = rust_checksums(tmp_path)
    assert set(rows) == set(written)
    for eid, frames in written.items():
        t, h, w, _ = frames.shape
        assert rows[eid] == {
            "id": eid,
            "frames": t,
            "height": h,
            "width": w,
            "sha256": frames_sha256(frames),
        }


def test_python_reads_rust_dataset(tmp_path: Path) -> None:
    """`a2r dataset synth` writes; Python decodes the same raw bytes Rust hashes."""
    out = tmp_path / "synth"
    run_a2r("dataset", "synth", "--out", str(out), "--episodes", "7", "--seed", "11")
    ds = EpisodeDataset.open(out)
    assert len(ds) == 7
    rows = rust_checksums(out)
    assert [r.id for r in ds] == list(rows)
    for record in ds:
        frames = ds.load_frames(record)
        row = rows[record.id]
        assert (row["frames"], row["height"], row["width"]) == frames.shape[:3]
        assert row["sha256"] == frames_sha256(frames)
        assert record.path == f"frames/{record.id}.png"
        assert record.metadata.get("synthetic") is True
        assert not np.array_equal(frames[0], frames[-1])
    assert {r.source for r in ds} <= {SOURCE_SCRIPTED, SOURCE_NEAR_SUCCESS, SOURCE_RANDOM}
    assert ds.successes() and ds.failures()
    # Python can append to a dataset Rust wrote, and Rust reads the result.
    extra = np.zeros((2, 3, 4, 3), dtype=np.uint8)
    extra[1] = 255
    with EpisodeWriter.append(out) as writer:
        assert len(writer) == 7
        writer.write("py-extra", extra, instruction="closing drawer", success=True)
    assert rust_checksums(out)["py-extra"]["sha256"] == frames_sha256(extra)


def test_rust_summary_matches_python(tmp_path: Path, rng: np.random.Generator) -> None:
    write_sample(tmp_path, rng)
    ds = EpisodeDataset.open(tmp_path)
    report = json.loads(run_a2r("dataset", "summary", str(tmp_path), "--json").stdout)
    summary = report["summary"]
    assert summary["total"] == {
        "episodes": len(ds),
        "successes": len(ds.successes()),
        "failures": len(ds.failures()),
    }
    assert summary["frames"] == sum(r.frames for r in ds)
    for task in ds.instructions():
        assert summary["by_instruction"][task]["episodes"] == len(ds.by_instruction(task))
    for variant in ds.variants():
        assert summary["by_variant"][variant]["episodes"] == len(ds.by_variant(variant))
    assert summary["by_source"]["sac"]["successes"] == 1


def test_rust_names_a_missing_frames_file(tmp_path: Path, rng: np.random.Generator) -> None:
    write_sample(tmp_path, rng)
    (tmp_path / "frames" / "cup.2.png").unlink()
    a2r = find_binary("a2r")
    result = subprocess.run(
        [str(a2r), "dataset", "checksum", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode != 0
    assert "cup.2.png" in result.stderr


def test_merge_links_every_episode_and_rust_reads_the_result(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "joint"
    first = write_sample(a, rng)
    second: dict[str, np.ndarray] = {}
    with EpisodeWriter.create(b) as writer:
        for i in range(3):
            second[f"c2r-{i}"] = random_frames(rng, 4, 6, 8)
            writer.write(
                f"c2r-{i}", second[f"c2r-{i}"], instruction="moving book up", success=i == 0
            )
    assert merge_datasets([a, b], out) == {str(a): 4, str(b): 3}
    ds = EpisodeDataset.open(out)
    assert [r.id for r in ds] == [*first, *second]
    for r in ds:
        src = (a if r.id in first else b) / "frames" / f"{r.id}.png"
        assert (out / r.path).stat().st_ino == src.stat().st_ino, "not a hard link"
        np.testing.assert_array_equal(ds.load_frames(r), {**first, **second}[r.id])
    merged = ds.get("drawer-0")
    assert merged is not None and merged.metadata == EpisodeDataset.open(a).records[0].metadata
    # The Rust reader takes the merged directory as it is: every frame decodes to the same bytes.
    rows = rust_checksums(out)
    assert {eid: row["sha256"] for eid, row in rows.items()} == {
        eid: frames_sha256(f) for eid, f in {**first, **second}.items()
    }
    # A rerun picks up what a source gained since, and keeps the rest.
    with EpisodeWriter.append(b) as writer:
        writer.write(
            "c2r-3", random_frames(rng, 2, 6, 8), instruction="moving book up", success=False
        )
    assert merge_datasets([a, b], out) == {str(a): 4, str(b): 4}
    assert len(EpisodeDataset.open(out)) == 8


def test_merge_refuses_an_id_in_two_sources(tmp_path: Path, rng: np.random.Generator) -> None:
    write_sample(tmp_path / "a", rng)
    write_sample(tmp_path / "b", rng)
    with pytest.raises(EpisodeFormatError, match="'drawer-0' is in both"):
        merge_datasets([tmp_path / "a", tmp_path / "b"], tmp_path / "joint")
    assert not (tmp_path / "joint" / INDEX_FILE).exists()


def test_merge_takes_only_the_episodes_keep_selects(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "joint"
    first = write_sample(a, rng)
    with EpisodeWriter.create(b) as writer:
        for i in range(4):
            writer.write(
                f"hard-{i}",
                random_frames(rng, 2, 6, 8),
                instruction="closing drawer",
                success=i < 2,
            )
    counts = merge_datasets([a, b], out, keep=lambda src, r: src != b or not r.success)
    assert counts == {str(a): 4, str(b): 2}
    ds = EpisodeDataset.open(out)
    assert [r.id for r in ds] == [*first, "hard-2", "hard-3"]
    assert not (out / "frames" / "hard-0.png").exists()
