"""Robot episodes on disk: reader and writer of the format of
``adapt2reward_train::data::episodes``.

The Rust training crate (``train/src/data/episodes/``) reads and writes the same format;
``docs/datasets.md`` is the reference. A dataset is a directory::

    DIR/episodes.jsonl     one JSON object per line, one line per episode
    DIR/frames/<id>.png    the episode's frames stacked vertically: 8-bit RGB, W wide, T*H high

Index fields: ``id`` (unique, ``[A-Za-z0-9][A-Za-z0-9._-]*``, at most 200 bytes), ``instruction``,
``success`` (bool), ``source`` (``"scripted"``, ``"random"``, ``"near_success"`` or any other
name), ``variant`` (scene variant, e.g. ``"train"``, ``"test1"``), ``seed`` (0 <= seed < 2**64),
``frames``, ``height``, ``width`` (>= 1), ``path`` (relative to DIR) and ``metadata`` (a free JSON
object; optional). Unknown fields are ignored; blank lines are skipped.

Frames are ``uint8`` arrays of shape ``(T, H, W, 3)``; :func:`frames_sha256` hashes their raw
bytes, as ``a2r dataset checksum`` does. :class:`EpisodeWriter` writes each PNG to a temporary
file, syncs and renames it, and only then appends and syncs the index line, so an episode is
complete exactly when its line is; :meth:`EpisodeWriter.append` resumes an interrupted collection
(keeping every complete line, dropping a torn last line). One writer per directory at a time.

>>> from adapt2reward_client.episodes import EpisodeDataset, EpisodeWriter
>>> with EpisodeWriter.create("data/drawer") as w:  # doctest: +SKIP
...     w.write("ep-0", video, instruction="closing drawer", success=True, source="scripted")
>>> ds = EpisodeDataset.open("data/drawer")  # doctest: +SKIP
>>> frames = ds.load_frames("ep-0")  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from PIL import Image

__all__ = [
    "FRAMES_DIR",
    "INDEX_FILE",
    "MAX_ID_LEN",
    "SOURCE_NEAR_SUCCESS",
    "SOURCE_RANDOM",
    "SOURCE_SCRIPTED",
    "EpisodeDataset",
    "EpisodeFormatError",
    "EpisodeRecord",
    "EpisodeWriter",
    "frames_sha256",
    "merge_datasets",
    "normalize_task",
    "validate_id",
]

INDEX_FILE = "episodes.jsonl"
FRAMES_DIR = "frames"
SOURCE_SCRIPTED = "scripted"
SOURCE_RANDOM = "random"
SOURCE_NEAR_SUCCESS = "near_success"
MAX_ID_LEN = 200
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*", re.ASCII)
_U64_LIMIT = 1 << 64


class EpisodeFormatError(ValueError):
    """A dataset directory does not follow the format (the message names the file and line)."""


def validate_id(episode_id: str) -> None:
    """Raise :class:`ValueError` unless ``episode_id`` is a valid episode id."""
    if (
        not isinstance(episode_id, str)
        or len(episode_id) > MAX_ID_LEN
        or not _ID_RE.fullmatch(episode_id)
    ):
        raise ValueError(
            f"episode id {episode_id!r}: must match [A-Za-z0-9][A-Za-z0-9._-]* and be at most "
            f"{MAX_ID_LEN} bytes"
        )


def normalize_task(text: str) -> str:
    """Lower case, white space collapsed: the form in which task texts compare (as in Rust)."""
    return " ".join(text.split()).lower()


def frames_sha256(frames: np.ndarray) -> str:
    """Lower-case hex sha256 of the raw bytes of a ``uint8`` ``(T, H, W, 3)`` array."""
    _check_frames(frames)
    return hashlib.sha256(np.ascontiguousarray(frames).tobytes()).hexdigest()


def _check_frames(frames: np.ndarray) -> None:
    if not isinstance(frames, np.ndarray):
        raise TypeError(f"frames must be a numpy.ndarray, got {type(frames).__name__}")
    if frames.dtype != np.uint8:
        raise TypeError(f"frames must be uint8, got {frames.dtype}")
    if frames.ndim != 4 or frames.shape[3] != 3:
        raise ValueError(f"frames must have shape (T, H, W, 3), got {frames.shape}")
    if min(frames.shape[:3]) < 1:
        raise ValueError(f"frames must have T, H, W >= 1, got {frames.shape}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_path(path: str) -> bool:
    """Relative, no ``..`` and not starting at ``.`` (the rule of Rust's ``Path::components``)."""
    if not path or path.startswith("/"):
        return False
    parts = path.split("/")
    return parts[0] != "." and ".." not in parts


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


@dataclass(frozen=True)
class EpisodeRecord:
    """One line of ``episodes.jsonl``."""

    id: str
    instruction: str
    success: bool
    source: str
    variant: str
    seed: int
    frames: int
    height: int
    width: int
    path: str
    metadata: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The index object, fields in the order the Rust writer uses."""
        return {
            "id": self.id,
            "instruction": self.instruction,
            "success": self.success,
            "source": self.source,
            "variant": self.variant,
            "seed": self.seed,
            "frames": self.frames,
            "height": self.height,
            "width": self.width,
            "path": self.path,
            "metadata": self.metadata,
        }

    def to_line(self) -> str:
        """The index line (compact JSON, no newline)."""
        return json.dumps(
            self.to_json(), ensure_ascii=False, separators=(",", ":"), allow_nan=False
        )

    @classmethod
    def from_json(cls, obj: object) -> EpisodeRecord:
        """Build and check a record from a parsed index object (raises :class:`ValueError`)."""
        if not isinstance(obj, dict):
            raise ValueError(f"expected a JSON object, got {type(obj).__name__}")
        strings = ("id", "instruction", "source", "variant", "path")
        ints = ("seed", "frames", "height", "width")
        for key in (*strings, "success", *ints):
            if key not in obj:
                raise ValueError(f"missing field `{key}`")
        for key in strings:
            if not isinstance(obj[key], str):
                raise ValueError(f"field `{key}` must be a string, got {obj[key]!r}")
        for key in ints:
            if not _is_int(obj[key]) or not 0 <= obj[key] < _U64_LIMIT:
                raise ValueError(f"field `{key}` must be a non-negative integer, got {obj[key]!r}")
        if not isinstance(obj["success"], bool):
            raise ValueError(f"field `success` must be a boolean, got {obj['success']!r}")
        metadata = obj.get("metadata", {})
        if not isinstance(metadata, dict):
            raise ValueError(f"field `metadata` must be an object, got {metadata!r}")
        record = cls(
            id=obj["id"],
            instruction=obj["instruction"],
            success=obj["success"],
            source=obj["source"],
            variant=obj["variant"],
            seed=obj["seed"],
            frames=obj["frames"],
            height=obj["height"],
            width=obj["width"],
            path=obj["path"],
            metadata=metadata,
        )
        record.validate()
        return record

    def validate(self) -> None:
        """Check the fields (everything but uniqueness); raises :class:`ValueError`."""
        validate_id(self.id)
        for key in ("instruction", "variant", "source"):
            if not getattr(self, key).strip():
                raise ValueError(f"episode {self.id}: empty {key}")
        if self.frames < 1 or self.height < 1 or self.width < 1:
            raise ValueError(
                f"episode {self.id}: frames, height and width must be >= 1 "
                f"(got {self.frames}, {self.height}, {self.width})"
            )
        if not _check_path(self.path):
            raise ValueError(
                f"episode {self.id}: path {self.path!r} must be relative to the dataset "
                "directory, without `..`"
            )


def _parse_index(path: Path, text: str) -> list[EpisodeRecord]:
    records: list[EpisodeRecord] = []
    first_line: dict[str, int] = {}
    lines = text.split("\n")
    torn = not text.endswith("\n")
    for number, raw in enumerate(lines, start=1):
        line = raw.removesuffix("\r")
        if not line.strip():
            continue
        try:
            obj = json.loads(line, parse_constant=_no_constants)
        except ValueError as err:
            at_end = torn and number == len(lines)
            hint = " (a torn last line? EpisodeWriter.append drops it)" if at_end else ""
            raise EpisodeFormatError(f"{path}: line {number}: invalid JSON: {err}{hint}") from err
        try:
            record = EpisodeRecord.from_json(obj)
        except ValueError as err:
            raise EpisodeFormatError(f"{path}: line {number}: {err}") from err
        if record.id in first_line:
            raise EpisodeFormatError(
                f"{path}: line {number}: duplicate episode id {record.id!r} "
                f"(first on line {first_line[record.id]})"
            )
        first_line[record.id] = number
        records.append(record)
    return records


def _read_text(path: Path) -> str:
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise EpisodeFormatError(f"{path}: not UTF-8: {err}") from err


def _line_is_complete(line: str) -> bool:
    if not line.strip():
        return True
    try:
        EpisodeRecord.from_json(json.loads(line, parse_constant=_no_constants))
    except ValueError:
        return False
    return True


class EpisodeWriter:
    """Appends episodes to a dataset directory; use :meth:`create` or :meth:`append`."""

    def __init__(
        self, root: Path, index: BinaryIO, records: list[EpisodeRecord], compress_level: int
    ) -> None:
        self._root = root
        self._index_path = root / INDEX_FILE
        self._index: BinaryIO | None = index
        self._records = records
        self._ids = {r.id for r in records}
        self._compress_level = compress_level

    @classmethod
    def create(cls, root: str | os.PathLike[str], *, compress_level: int = 6) -> EpisodeWriter:
        """Start a new dataset in ``root`` (created if needed); fails if it already has episodes.

        ``compress_level`` is zlib's level for the PNGs (0-9; lower is faster, still lossless).
        """
        root = Path(root)
        index_path = root / INDEX_FILE
        if index_path.exists() and _read_text(index_path).strip():
            raise FileExistsError(
                f"{index_path} already holds episodes: use EpisodeWriter.append to add to it"
            )
        (root / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        return cls(root, index_path.open("wb"), [], compress_level)

    @classmethod
    def append(cls, root: str | os.PathLike[str], *, compress_level: int = 6) -> EpisodeWriter:
        """Open ``root`` for appending (a new dataset if it has no index).

        Keeps the existing episodes, drops a torn (unterminated, invalid) last line, and raises
        :class:`EpisodeFormatError` on any other bad line.
        """
        root = Path(root)
        index_path = root / INDEX_FILE
        if not index_path.exists():
            return cls.create(root, compress_level=compress_level)
        (root / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        text = _read_text(index_path)
        index = index_path.open("ab")
        try:
            if text and not text.endswith("\n"):
                start = text.rfind("\n") + 1
                if _line_is_complete(text[start:]):
                    index.write(b"\n")
                    index.flush()
                    text += "\n"
                else:
                    warnings.warn(
                        f"{index_path}: dropping a torn last line (an interrupted write): "
                        f"{text[start:]!r}",
                        stacklevel=2,
                    )
                    index.truncate(len(text[:start].encode("utf-8")))
                    text = text[:start]
            records = _parse_index(index_path, text)
        except BaseException:
            index.close()
            raise
        return cls(root, index, records, compress_level)

    @property
    def root(self) -> Path:
        return self._root

    @property
    def records(self) -> tuple[EpisodeRecord, ...]:
        """Complete episodes, in index order."""
        return tuple(self._records)

    def contains(self, episode_id: str) -> bool:
        """Whether an episode with this id is already complete."""
        return episode_id in self._ids

    def __contains__(self, episode_id: object) -> bool:
        return episode_id in self._ids

    def __len__(self) -> int:
        return len(self._records)

    def write(
        self,
        episode_id: str,
        frames: np.ndarray,
        *,
        instruction: str,
        success: bool,
        source: str = "other",
        variant: str = "train",
        seed: int = 0,
        metadata: Mapping[str, Any] | None = None,
    ) -> EpisodeRecord:
        """Write one episode: ``frames`` is ``uint8`` of shape ``(T, H, W, 3)``.

        The PNG is written atomically first, then the index line is appended and synced.
        """
        if self._index is None:
            raise ValueError("EpisodeWriter is closed")
        validate_id(episode_id)
        if episode_id in self._ids:
            raise ValueError(f"{self._index_path}: episode id {episode_id!r} is already written")
        _check_frames(frames)
        if not isinstance(success, bool):
            raise TypeError(f"success must be a bool, got {success!r}")
        if not _is_int(seed) or not 0 <= seed < _U64_LIMIT:
            raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
        meta = dict(metadata or {})
        if not all(isinstance(k, str) for k in meta):
            raise TypeError("metadata keys must be strings")
        t, h, w = (int(x) for x in frames.shape[:3])
        record = EpisodeRecord(
            id=episode_id,
            instruction=instruction,
            success=success,
            source=source,
            variant=variant,
            seed=seed,
            frames=t,
            height=h,
            width=w,
            path=f"{FRAMES_DIR}/{episode_id}.png",
            metadata=meta,
        )
        record.validate()
        line = (record.to_line() + "\n").encode("utf-8")  # fails early on non-JSON metadata

        final = self._root / record.path
        tmp = self._root / FRAMES_DIR / f".{episode_id}.png.tmp"
        strip = np.ascontiguousarray(frames).reshape(t * h, w, 3)
        image = Image.fromarray(strip)
        try:
            with tmp.open("wb") as f:
                image.save(f, format="PNG", compress_level=self._compress_level)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

        self._index.write(line)
        self._index.flush()
        os.fsync(self._index.fileno())
        self._ids.add(episode_id)
        self._records.append(record)
        return record

    def close(self) -> None:
        if self._index is not None:
            self._index.close()
            self._index = None

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@contextmanager
def _allow_pixels(pixels: int) -> Iterator[None]:
    """Lift Pillow's decompression-bomb limit for a file whose size the index already vouches
    for. Only touches the (process-global) limit when the image exceeds it."""
    limit = Image.MAX_IMAGE_PIXELS
    if limit is None or pixels <= limit:
        yield
        return
    Image.MAX_IMAGE_PIXELS = pixels
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            yield
    finally:
        Image.MAX_IMAGE_PIXELS = limit


class EpisodeDataset:
    """A dataset directory opened for reading; frames are decoded on demand."""

    def __init__(self, root: Path, records: list[EpisodeRecord]) -> None:
        self._root = root
        self._records = tuple(records)
        self._by_id = {r.id: r for r in records}

    @classmethod
    def open(cls, root: str | os.PathLike[str]) -> EpisodeDataset:
        """Read and check ``root/episodes.jsonl``.

        Raises :class:`EpisodeFormatError` naming the file and line on bad JSON, a bad field or a
        duplicate id, and :class:`FileNotFoundError` if there is no index.
        """
        root = Path(root)
        index_path = root / INDEX_FILE
        return cls(root, _parse_index(index_path, _read_text(index_path)))

    @property
    def root(self) -> Path:
        return self._root

    @property
    def records(self) -> tuple[EpisodeRecord, ...]:
        """All episodes, in index order."""
        return self._records

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[EpisodeRecord]:
        return iter(self._records)

    def __contains__(self, episode_id: object) -> bool:
        return episode_id in self._by_id

    def get(self, episode_id: str) -> EpisodeRecord | None:
        return self._by_id.get(episode_id)

    def frames_path(self, record: EpisodeRecord) -> Path:
        return self._root / record.path

    def load_frames(self, record: EpisodeRecord | str) -> np.ndarray:
        """Decode an episode's frames to ``uint8`` ``(T, H, W, 3)``, checked against its record.

        A missing frames file raises :class:`FileNotFoundError` naming it.
        """
        if isinstance(record, str):
            found = self.get(record)
            if found is None:
                raise KeyError(f"{self._root / INDEX_FILE}: no episode {record!r}")
            record = found
        path = self.frames_path(record)
        t, h, w = record.frames, record.height, record.width
        with _allow_pixels(t * h * w), Image.open(path) as image:
            if image.format != "PNG":
                raise EpisodeFormatError(f"{path}: not a PNG ({image.format})")
            rawmode = image.tile[0].args if image.tile else None
            if isinstance(rawmode, tuple):
                rawmode = rawmode[0] if rawmode else None
            if image.mode != "RGB" or rawmode != "RGB" or getattr(image, "n_frames", 1) != 1:
                found = f"{image.mode} ({rawmode})"
                raise EpisodeFormatError(f"{path}: PNG is {found}, the format needs 8-bit RGB")
            if image.size != (w, t * h):
                raise EpisodeFormatError(
                    f"{path}: PNG is {image.size[0]}x{image.size[1]}, episode {record.id} says "
                    f"{t} frames of {w}x{h} (so {w}x{t * h})"
                )
            data = np.array(image, dtype=np.uint8)
        return data.reshape(t, h, w, 3)

    def check_files(self) -> None:
        """Raise :class:`FileNotFoundError` for the first record whose frames file is missing."""
        for r in self._records:
            path = self.frames_path(r)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: frames file of episode {r.id} is missing")

    def filter(self, pred: Callable[[EpisodeRecord], bool]) -> list[EpisodeRecord]:
        return [r for r in self._records if pred(r)]

    def by_instruction(self, instruction: str) -> list[EpisodeRecord]:
        """Episodes of one task (compared after :func:`normalize_task`)."""
        want = normalize_task(instruction)
        return self.filter(lambda r: normalize_task(r.instruction) == want)

    def by_variant(self, variant: str) -> list[EpisodeRecord]:
        return self.filter(lambda r: r.variant == variant)

    def by_source(self, source: str) -> list[EpisodeRecord]:
        return self.filter(lambda r: r.source == source)

    def successes(self) -> list[EpisodeRecord]:
        return self.filter(lambda r: r.success)

    def failures(self) -> list[EpisodeRecord]:
        return self.filter(lambda r: not r.success)

    def instructions(self) -> list[str]:
        return sorted({r.instruction for r in self._records})

    def variants(self) -> list[str]:
        return sorted({r.variant for r in self._records})


def merge_datasets(
    sources: list[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    keep: Callable[[Path, EpisodeRecord], bool] | None = None,
) -> dict[str, int]:
    """Merge dataset directories into ``out`` (e.g. two domains, to train one model on both).

    ``out`` gets every source's episodes in order and hard links to their frames files (a copy
    where the filesystem cannot link), so nothing is duplicated on disk. Ids must be unique
    across the sources (:class:`EpisodeFormatError` otherwise, naming both). Rerunning is
    cheap and picks up episodes added to a source since: files already there are kept and the
    index is rewritten atomically. ``keep(source, record)``, where given, selects the episodes
    taken (e.g. only a source's failures). Returns the number of episodes taken from each
    source.
    """
    out = Path(out)
    (out / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    origin: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for src in map(Path, sources):
        data = EpisodeDataset.open(src)
        taken = 0
        for r in data:
            if keep is not None and not keep(src, r):
                continue
            taken += 1
            if r.id in origin:
                raise EpisodeFormatError(f"episode id {r.id!r} is in both {origin[r.id]} and {src}")
            origin[r.id] = src
            rel = f"{FRAMES_DIR}/{Path(r.path).name}"
            dst = out / rel
            if not dst.exists():
                try:
                    os.link(data.frames_path(r), dst)
                except OSError:
                    shutil.copy2(data.frames_path(r), dst)
            lines.append(replace(r, path=rel).to_line())
        counts[str(src)] = taken
    tmp = out / (INDEX_FILE + ".part")
    tmp.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    os.replace(tmp, out / INDEX_FILE)
    return counts
