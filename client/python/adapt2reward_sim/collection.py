"""The balanced, resumable collection loop both simulator packages use: attempts are played
without rendering until the requested numbers of successes and failures are planned, then only
the kept ones are replayed with frames (and must give the same outcome) and written. Attempt
``i`` is seeded from ``i``, so a rerun into the same dataset resumes after the last one written.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from adapt2reward_client.episodes import INDEX_FILE, EpisodeWriter


class Attempt(Protocol):
    index: int
    success: bool


class PlayedAttempt(Attempt, Protocol):
    """An attempt replayed with frames, as the collectors write it (read-only members, so
    each collector's dataclass fits with its own, narrower types)."""

    @property
    def kind(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def frames(self) -> np.ndarray | None: ...
    @property
    def values(self) -> Mapping[str, Any]: ...


A = TypeVar("A", bound=Attempt)


def open_writer(out: Path) -> EpisodeWriter:
    """A writer appending to the dataset at ``out``, created if it is not there."""
    return EpisodeWriter.append(out) if (out / INDEX_FILE).is_file() else EpisodeWriter.create(out)


def write_attempt(
    writer: EpisodeWriter,
    episode_id: str,
    a: PlayedAttempt,
    *,
    instruction: str,
    source: str,
    variant: str,
    metadata: dict[str, Any],
) -> None:
    """Writes attempt ``a`` as episode ``episode_id``: its frames and outcome, and metadata
    starting with the attempt index, its generator (``a.kind``) and the criterion's values."""
    if a.frames is None:
        raise RuntimeError(f"{episode_id}: attempt {a.index} replayed without frames")
    writer.write(
        episode_id,
        a.frames,
        instruction=instruction,
        success=a.success,
        source=source,
        variant=variant,
        seed=a.seed,
        metadata={"attempt": a.index, "generator": a.kind, "criterion": a.values, **metadata},
    )


def resume(writer: EpisodeWriter, prefix: str) -> tuple[dict[bool, int], int]:
    """Successes and failures already written under ids ``prefix-…``, and the next attempt."""
    mine = [r for r in writer.records if r.id.startswith(prefix + "-")]
    have = {True: sum(r.success for r in mine), False: sum(not r.success for r in mine)}
    start = 1 + max((int(r.metadata.get("attempt", -1)) for r in mine), default=-1)
    return have, start


def collect_balanced(
    have: dict[bool, int],
    want: dict[bool, int],
    start: int,
    limit: int,
    outcomes: Callable[[range], Iterable[tuple[int, bool]]],
    replay: Callable[[list[int]], Iterable[A]],
    record: Callable[[A], None],
    after_batch: Callable[[int], None] | None = None,
) -> dict[bool, int]:
    """Plays attempts from ``start`` (below ``limit``) until ``have`` reaches ``want``:
    ``outcomes(batch)`` gives (index, success) without rendering, ``replay(indices)`` the kept
    attempts with frames, ``record`` writes one. Returns the counts reached."""
    nxt = start
    while nxt < limit and (have[True] < want[True] or have[False] < want[False]):
        need = sum(max(0, want[k] - have[k]) for k in (True, False))
        batch = range(nxt, min(limit, nxt + max(16, min(256, 3 * need))))
        planned = dict(have)
        keep: dict[int, bool] = {}
        last = nxt - 1
        for i, ok in outcomes(batch):
            last = i
            if planned[ok] < want[ok]:
                keep[i] = ok
                planned[ok] += 1
            if planned[True] >= want[True] and planned[False] >= want[False]:
                break
        nxt = last + 1
        for a in replay(list(keep)):
            if a.success != keep[a.index]:
                raise RuntimeError(
                    f"attempt {a.index} replayed with rendering gave a different outcome"
                )
            record(a)
            have[a.success] += 1
        if after_batch is not None:
            after_batch(nxt)
    return have
