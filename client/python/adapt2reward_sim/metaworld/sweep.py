"""``python -m adapt2reward_sim.metaworld.sweep``: how well a served reward separates success
from failure from cameras, lights and colours it was not trained on.

Three steps, each resumable (rerun the same command to continue):

- ``collect --out DATA``: held-out episodes for every *cell* of the sweep and every target task,
  balanced successes and failures (labels from the simulator's criteria; cup directions follow
  the cell's camera, see ``appearance.oriented_task``), fresh attempt seeds (``1000 + cell``).
  The cells (``cells()``):
  - a camera grid around the table: azimuth offsets from the training camera of -120° to +120°
    in steps of 30°, elevations -15°, -40°, -65°, at 1.3 m, with a per-cell look-at jitter;
  - distances 0.8 m and 1.8 m at offsets 0° and +60°;
  - at the training camera: the three test colour schemes and three lighting changes.
  A cell only counts where the task's objects are visible: MuJoCo's segmentation rendering
  counts their pixels at the start (``MetaWorldTaskEnv.object_pixels``); a cell with fewer
  than ``max(30, 0.35 x the training camera's count x (0.95 m / distance)²)`` is recorded as
  not visible and skipped.
  Episodes keep 8 frames: the segment middles (env frames 8, 23, 38, 53) and the segment ends
  (15, 30, 45, 60) of T = 4, and the criterion's verdict at each (``success_at_stored_frames``).
  Output: the robot-episode format (docs/datasets.md) plus ``cells.jsonl``.
- ``score --data DATA --addr HOST:PORT --out DIR``: scores every episode through the server
  (the frames of the served model's sampling rule), caches the scores per episode
  (``scores.jsonl``), and writes per task x cell the ROC-AUC of the reward and of the success
  probability with their 95% intervals (DeLong): ``auc.csv``, ``auc.md``, ``auc.png`` (a heat
  map over azimuth x elevation per task, and the appearance cells). ``--first N`` counts each
  cell's first N episodes of each label only (a ``--per-class 16`` sweep holds the 8 + 8 one).
  ``--zoom Z`` sends each frame's central Z fraction instead (test-time magnification).
- ``combine --data DATA --runs DIR... --out DIR``: a run whose per-episode scores are the means
  of several scored runs' (e.g. ``--zoom 1`` and ``--zoom 0.7``: multi-scale at test time).
- ``report --runs DIR... --out OUT``: one table and plot comparing models (one row per model).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from adapt2reward_client.episodes import EpisodeDataset, EpisodeWriter

from . import collect
from .appearance import (
    NAMED_LIGHTINGS,
    Lighting,
    camera_at,
    in_heldout_band,
    oriented_task,
)
from .env import MetaWorldTaskEnv
from .tasks import TARGET_TASKS, get_task
from .variants import TRAIN_CAMERA, SceneVariant, random_colours

# A scored run's key: an episode id, or (episode id, zoom).
K = TypeVar("K", str, tuple[str, float])

AZIMUTHS = (-120, -90, -60, -30, 0, 30, 60, 90, 120)
ELEVATIONS = (-15, -40, -65)
GRID_DISTANCE = 1.3
STORED_FRAMES = (8, 15, 23, 30, 38, 45, 53, 60)
"""Env frames kept per episode: segment middles and ends of T = 4 over 60 actions."""
RULE_FRAMES = {
    "segment_middle": (8, 23, 38, 53),
    "segment_end": (15, 30, 45, 60),
}
SEED_BASE = 1000
MAX_ATTEMPTS = 240


@dataclass(frozen=True)
class Cell:
    """One scene of the sweep."""

    name: str
    kind: str
    """``camera``, ``distance``, ``colours`` or ``lighting``."""
    index: int
    azimuth_offset: float
    elevation: float
    distance: float
    lookat_jitter: tuple[float, float] = (0.0, 0.0)
    colour_seed: int | None = None
    lighting: str | None = None

    def variant(self) -> SceneVariant:
        cam = camera_at(self.azimuth_offset, self.elevation, self.distance, self.lookat_jitter)
        if self.kind in ("colours", "lighting"):
            cam = TRAIN_CAMERA
        colours = random_colours(self.colour_seed) if self.colour_seed is not None else None
        v = SceneVariant(name=self.name, camera=cam)  # type: ignore[arg-type]
        return replace(v, colours=colours) if colours is not None else v

    def light(self) -> Lighting:
        return NAMED_LIGHTINGS[self.lighting] if self.lighting else Lighting()

    def heldout_band(self) -> bool:
        return in_heldout_band(self.variant().camera)


def _signed(v: float) -> str:
    """``p060``, ``m120``, ``000``: a signed angle as episode ids allow it."""
    n = round(v)
    return f"{'p' if n > 0 else 'm' if n < 0 else ''}{abs(n):03d}"


def cells() -> list[Cell]:
    """Every cell of the sweep, in a fixed order (the order seeds them)."""
    out: list[Cell] = []

    def jitter(i: int) -> tuple[float, float]:
        rng = np.random.default_rng([i, 0x5EE])
        return (
            round(float(rng.uniform(-0.04, 0.04)), 4),
            round(float(rng.uniform(-0.04, 0.04)), 4),
        )

    for el in ELEVATIONS:
        for az in AZIMUTHS:
            i = len(out)
            out.append(
                Cell(
                    f"cam_az{_signed(az)}_el{_signed(el)}",
                    "camera",
                    i,
                    az,
                    el,
                    GRID_DISTANCE,
                    jitter(i),
                )
            )
    for az in (0, 60):
        for d in (0.8, 1.8):
            i = len(out)
            out.append(
                Cell(f"dist_az{_signed(az)}_d{d:.1f}", "distance", i, az, -40.0, d, jitter(i))
            )
    for s in (0, 1, 2):
        out.append(Cell(f"colours_test{s}", "colours", len(out), 0.0, -40.0, 0.95, colour_seed=s))
    for name in NAMED_LIGHTINGS:
        out.append(Cell(f"light_{name}", "lighting", len(out), 0.0, -40.0, 0.95, lighting=name))
    return out


# ------------------------------------------------------------------------------ collection

_ENVS: dict[str, MetaWorldTaskEnv] = {}
_REF_PIXELS: dict[str, int] = {}


def _env_for(task: str) -> MetaWorldTaskEnv:
    if task not in _ENVS:
        env = MetaWorldTaskEnv(task, "train")
        env.reset(SEED_BASE)
        _REF_PIXELS[task] = env.object_pixels()
        _ENVS[task] = env
    return _ENVS[task]


def _collect_cell(job: tuple[str, Cell, int, set[str], int]) -> dict[str, Any]:
    """Collect one (task, cell) in this worker: visibility first, then balanced episodes."""
    task, cell, per_class, have, seed_base = job
    env = _env_for(task)
    variant = cell.variant()
    env.set_scene(variant, cell.light())
    env.set_task(oriented_task(get_task(task), variant.camera))
    collect._ENV = env  # collect.attempt plays on the worker's env
    collect._SCENE = None
    seed = seed_base + cell.index
    env.reset(seed * 1_000_003)
    px = env.object_pixels()
    # Apparent size falls as 1/distance²: compare with the training camera's count at its
    # distance, scaled to this camera's.
    scale = (TRAIN_CAMERA.distance / variant.camera.distance) ** 2
    threshold = max(30, int(0.35 * _REF_PIXELS[task] * scale))
    info: dict[str, Any] = {
        "task": task,
        "cell": cell.name,
        "object_pixels": px,
        "threshold": threshold,
        "visible": px >= threshold,
        "episodes": [],
    }
    if not info["visible"]:
        return info
    want = {True: per_class, False: per_class}
    got = {True: 0, False: 0}
    for i in range(MAX_ATTEMPTS):
        if got[True] >= want[True] and got[False] >= want[False]:
            break
        a = collect.attempt(i, seed, ())
        if got[a.success] >= want[a.success]:
            continue
        got[a.success] += 1
        ep_id = f"{get_task(task).key}-{cell.name}-{i:06d}"
        if ep_id in have:
            continue
        r = collect.attempt(i, seed, STORED_FRAMES)
        if r.success != a.success:
            raise RuntimeError(f"{ep_id}: replay with rendering gave another outcome")
        info["episodes"].append((ep_id, r))
    info["successes"], info["failures"] = got[True], got[False]
    return info


def cmd_collect(args: argparse.Namespace) -> int:
    out: Path = args.out
    writer = (
        EpisodeWriter.append(out)
        if (out / "episodes.jsonl").is_file()
        else EpisodeWriter.create(out)
    )
    have = {r.id for r in writer.records}
    cells_path = out / "cells.jsonl"
    done = set()
    if cells_path.is_file():
        for line in cells_path.read_text().splitlines():
            if line.strip():
                o = json.loads(line)
                done.add((o["task"], o["cell"]))
    all_cells = [c for c in cells() if not args.cells or c.name in args.cells]
    jobs = [
        (
            get_task(t).key,
            c,
            args.per_class,
            {i for i in have if i.startswith(f"{get_task(t).key}-{c.name}-")},
            args.seed_base,
        )
        for c in all_cells
        for t in args.tasks
        if (get_task(t).key, c.name) not in done
    ]
    total = len(jobs) + len(done)
    print(f"sweep collect: {len(done)}/{total} cells done, {len(jobs)} to go", file=sys.stderr)
    t0 = time.time()
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool, cells_path.open("a") as cf:
        for k, info in enumerate(pool.imap_unordered(_collect_cell, jobs), 1):
            task = info["task"]
            spec = get_task(task)
            cell = next(c for c in all_cells if c.name == info["cell"])
            for ep_id, a in info.pop("episodes"):
                collect.write_attempt(writer, ep_id, a, spec, cell.name, STORED_FRAMES)
            cf.write(json.dumps(info) + "\n")
            cf.flush()
            el = time.time() - t0
            print(
                f"[{len(done) + k}/{total}] {task} {info['cell']}: "
                f"{'visible' if info['visible'] else 'NOT visible'} ({info['object_pixels']} px)"
                f" {info.get('successes', 0)}+{info.get('failures', 0)} episodes; "
                f"{el:.0f} s, ~{el / k * (len(jobs) - k):.0f} s left",
                file=sys.stderr,
                flush=True,
            )
    writer.close()
    return 0


# ------------------------------------------------------------------------------ scoring


def _pair_wins(pos: Sequence[float], neg: Sequence[float]) -> np.ndarray:
    """[successes, failures]: 1 where the success scores higher, 0.5 on a tie, else 0."""
    p = np.asarray(pos, dtype=np.float64)[:, None]
    n = np.asarray(neg, dtype=np.float64)[None, :]
    return (p > n) + 0.5 * (p == n)


def roc_auc(pos: Sequence[float], neg: Sequence[float]) -> float:
    """P(score of a success > score of a failure), ties counting half; NaN without both."""
    if not pos or not neg:
        return math.nan
    return float(_pair_wins(pos, neg).mean())


def auc_interval(pos: Sequence[float], neg: Sequence[float]) -> tuple[float, float]:
    """The 95% interval of ``roc_auc(pos, neg)``: DeLong's variance of the AUC (the per-success
    and per-failure components' variances over their counts), normal approximation, clipped to
    [0, 1]; (NaN, NaN) with fewer than 2 of either. A cell whose every pair is ordered gets zero
    width: its upper bound (what ``summary``'s ``below_target`` reads) is exact there."""
    if len(pos) < 2 or len(neg) < 2:
        return math.nan, math.nan
    psi = _pair_wins(pos, neg)
    auc = float(psi.mean())
    var = psi.mean(axis=1).var(ddof=1) / len(pos) + psi.mean(axis=0).var(ddof=1) / len(neg)
    half = 1.959964 * math.sqrt(float(var))
    return max(0.0, auc - half), min(1.0, auc + half)


def first_per_class(items: list[tuple[Any, Any]], first: int | None) -> list[tuple[Any, Any]]:
    """The first ``first`` successes and ``first`` failures of a cell's (record, score) pairs by
    episode id (the collection's attempt order; all where ``first`` is None): a sweep collected
    with ``--per-class 16`` holds the 8 + 8 sweep's episodes as its first 8 of each label."""
    if first is None:
        return items
    ordered = sorted(items, key=lambda it: it[0].id)
    wins = [it for it in ordered if it[0].success][:first]
    return wins + [it for it in ordered if not it[0].success][:first]


def rule_name(info: Any) -> str:
    """The served model's sampling rule, if the sweep's stored frames serve it."""
    name = getattr(info.sampling, "name", str(info.sampling)).lower()
    if info.frames_per_trajectory != 4 or name not in RULE_FRAMES:
        raise SystemExit(
            f"the sweep stores the frames of T = 4 under {sorted(RULE_FRAMES)}; the served model "
            f"has T = {info.frames_per_trajectory} and rule {name!r}"
        )
    return name


def cmd_score(args: argparse.Namespace) -> int:
    from adapt2reward_client import RewardClient

    ds = EpisodeDataset.open(args.data)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    scores_path = out / "scores.jsonl"
    with RewardClient(args.addr) as client:
        client.wait_for_health(timeout=args.wait)
        info = client.info()
        rule = rule_name(info)
        pick = [STORED_FRAMES.index(f) for f in RULE_FRAMES[rule]]
        scored: dict[str, dict[str, Any]] = {}
        if scores_path.is_file():
            for line in scores_path.read_text().splitlines():
                o = json.loads(line)
                if score_matches(o, info.model_id, info.content_hash, rule, args.zoom):
                    scored[o["id"]] = o
        todo = [r for r in ds.records if r.id not in scored]
        print(
            f"sweep score: model {info.model_id} ({rule}), {len(scored)} scored, {len(todo)} to go",
            file=sys.stderr,
        )
        by_instr: dict[str, list[Any]] = {}
        for r in todo:
            by_instr.setdefault(r.instruction, []).append(r)
        t0 = time.time()
        n_done = 0
        with scores_path.open("a") as f:
            for instr, recs in by_instr.items():
                for i in range(0, len(recs), args.batch):
                    chunk = recs[i : i + args.batch]
                    videos = [centre_crop(ds.load_frames(r.id)[pick], args.zoom) for r in chunk]
                    res = client.score(instr, videos)
                    for r, s in zip(chunk, res, strict=True):
                        o = {
                            "id": r.id,
                            "model_id": info.model_id,
                            "content_hash": info.content_hash,
                            "rule": rule,
                            "zoom": args.zoom,
                            "reward": s.reward,
                            "success_probability": s.success_probability,
                        }
                        scored[r.id] = o
                        f.write(json.dumps(o) + "\n")
                    f.flush()
                    n_done += len(chunk)
                    el = time.time() - t0
                    print(
                        f"[{n_done}/{len(todo)}] {el:.0f} s, "
                        f"~{el / n_done * (len(todo) - n_done):.0f} s left",
                        file=sys.stderr,
                        flush=True,
                    )
    rows = auc_rows(ds, scored, args.first)
    meta = {
        "first": args.first,
        "model_id": info.model_id,
        "content_hash": info.content_hash,
        "views": list(info.views),
        "rule": rule,
        "zoom": args.zoom,
        "label": args.label or info.model_id,
    }
    write_run(rows, meta, out)
    print(summary_line(rows, meta["label"]))
    return 0


def score_matches(
    line: dict[str, Any], model_id: str, content_hash: str | None, rule: str, zoom: float
) -> bool:
    """Whether a cached score line (``scores.jsonl``) is this run's: the same model, sampling
    rule and zoom, and the same content hash (which tells apart one model's settings, e.g. its
    views) where both the line and the run record one (older lines and runs do not)."""
    same_hash = content_hash is None or line.get("content_hash", content_hash) == content_hash
    return (
        same_hash
        and line["model_id"] == model_id
        and line["rule"] == rule
        and line.get("zoom", 1.0) == zoom
    )


def centre_crop(frames: np.ndarray, zoom: float) -> np.ndarray:
    """(n, H, W, 3) frames cut to their central ``zoom`` fraction of each side (``zoom`` = 1:
    unchanged); the server resizes them to the model's input, so the centre is seen magnified."""
    if not 0.0 < zoom <= 1.0:
        raise ValueError(f"zoom must be in (0, 1], got {zoom}")
    if zoom == 1.0:
        return frames
    h, w = frames.shape[1:3]
    ch, cw = max(1, round(h * zoom)), max(1, round(w * zoom))
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    return np.ascontiguousarray(frames[:, y0 : y0 + ch, x0 : x0 + cw])


def auc_rows(
    ds: Any, scored: dict[str, dict[str, Any]], first: int | None = None
) -> list[dict[str, Any]]:
    """Per (task, cell): AUCs of the reward and the success probability with their 95%
    intervals (``auc_interval``), counts; over each cell's first ``first`` episodes of each
    label where given (``first_per_class``)."""
    by_cell = {c.name: c for c in cells()}
    groups: dict[tuple[str, str], list[tuple[Any, dict[str, Any]]]] = {}
    for r in ds.records:
        if r.id in scored and r.variant in by_cell:
            groups.setdefault((str(r.metadata.get("task_key")), r.variant), []).append(
                (r, scored[r.id])
            )
    rows = []
    for (task, cname), all_items in sorted(groups.items()):
        c = by_cell[cname]
        items = first_per_class(all_items, first)
        pos = [s["reward"] for r, s in items if r.success]
        neg = [s["reward"] for r, s in items if not r.success]
        pp = [s["success_probability"] for r, s in items if r.success]
        pn = [s["success_probability"] for r, s in items if not r.success]
        has_p = all(v is not None for v in pp + pn)
        late = sum(
            1
            for r, _ in items
            if len(r.metadata.get("success_at_stored_frames", [])) == len(STORED_FRAMES)
            and r.metadata["success_at_stored_frames"][6] != r.success
        )
        lo, hi = auc_interval(pos, neg)
        p_lo, p_hi = auc_interval(pp, pn) if has_p else (math.nan, math.nan)
        rows.append(
            {
                "task": task,
                "instruction": get_task(task).instruction,
                "cell": cname,
                "kind": c.kind,
                "azimuth_offset": c.azimuth_offset,
                "elevation": c.elevation,
                "distance": c.distance,
                "heldout_band": c.heldout_band() if c.kind in ("camera", "distance") else False,
                "successes": len(pos),
                "failures": len(neg),
                "late_changes": late,
                "auc_reward": roc_auc(pos, neg),
                "auc_success_probability": roc_auc(pp, pn) if has_p else math.nan,
                "auc_reward_lo95": lo,
                "auc_reward_hi95": hi,
                "auc_success_probability_lo95": p_lo,
                "auc_success_probability_hi95": p_hi,
                "mean_reward_success": float(np.mean(pos)) if pos else math.nan,
                "mean_reward_failure": float(np.mean(neg)) if neg else math.nan,
            }
        )
    return rows


def _fmt(v: float) -> str:
    return "n/a" if isinstance(v, float) and math.isnan(v) else f"{v:.3f}"


def _count(v: float) -> str:
    return "n/a" if isinstance(v, float) and math.isnan(v) else str(int(v))


def _aucs(
    rows: list[dict[str, Any]], task: str, keep: Any, field: str = "auc_reward"
) -> list[float]:
    """``field`` of ``task``'s rows that ``keep`` selects, where the row has it (not NaN)."""
    vals = [r.get(field, math.nan) for r in rows if r["task"] == task and keep(r)]
    return [v for v in vals if not math.isnan(v)]


# Issue 9's sweep targets: the AUC every visible camera cell should reach, per task.
TARGET_AUC = {
    "close_drawer": 0.90,
    "move_faucet_handle": 0.90,
    "push_cup_away": 0.80,
    "push_cup_left_to_right": 0.80,
}


def _camera_cell(r: dict[str, Any]) -> bool:
    return r["kind"] in ("camera", "distance")


def _below(rows: list[dict[str, Any]], task: str, field: str, target: float) -> float:
    """Camera cells of ``task`` whose upper 95% bound ``field`` is under ``target`` (NaN where
    the rows have no bounds: runs scored before the intervals)."""
    his = _aucs(rows, task, _camera_cell, field)
    return float(sum(h < target for h in his)) if his else math.nan


def summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per task: mean and minimum AUC over the visible camera cells and how many reach the
    task's target (`TARGET_AUC`), and how many are below it beyond their sampling error (the 95%
    interval's upper bound under the target; NaN for runs written before the intervals), for
    the reward and (`p_…`) the success probability; the held-out band's mean, the appearance
    cells' mean (reward)."""
    out: dict[str, dict[str, float]] = {}
    for task in sorted({r["task"] for r in rows}):
        target = TARGET_AUC.get(task, 0.90)
        cam = _aucs(rows, task, _camera_cell)
        pcam = _aucs(rows, task, _camera_cell, "auc_success_probability")
        band = _aucs(rows, task, lambda r: r["heldout_band"])
        app = _aucs(rows, task, lambda r: r["kind"] in ("colours", "lighting"))
        out[task] = {
            "camera_mean": float(np.mean(cam)) if cam else math.nan,
            "camera_min": float(np.min(cam)) if cam else math.nan,
            "at_target": float(sum(a >= target for a in cam)),
            "below_target": _below(rows, task, "auc_reward_hi95", target),
            "band_mean": float(np.mean(band)) if band else math.nan,
            "appearance_mean": float(np.mean(app)) if app else math.nan,
            "cells": float(len(cam)),
            "p_camera_mean": float(np.mean(pcam)) if pcam else math.nan,
            "p_camera_min": float(np.min(pcam)) if pcam else math.nan,
            "p_at_target": float(sum(a >= target for a in pcam)),
            "p_below_target": _below(rows, task, "auc_success_probability_hi95", target),
        }
    return out


def read_auc_csv(path: Path) -> list[dict[str, Any]]:
    """The rows `write_run` wrote to auc.csv, with their numbers and flags parsed back."""
    rows: list[dict[str, Any]] = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = dict(r)
            # Columns an older run lacks (the success probability, the intervals) read as NaN.
            for k in (
                *("azimuth_offset", "elevation", "distance", "auc_reward"),
                *("auc_success_probability", "auc_reward_lo95", "auc_reward_hi95"),
                *("auc_success_probability_lo95", "auc_success_probability_hi95"),
            ):
                v = r.get(k) or ""
                row[k] = float(v) if v not in ("", "nan") else math.nan
            row["heldout_band"] = r["heldout_band"] == "True"
            rows.append(row)
    return rows


def summary_line(rows: list[dict[str, Any]], label: str) -> str:
    s = summary(rows)
    parts = [
        f"{t}: mean {_fmt(v['camera_mean'])} min {_fmt(v['camera_min'])}" for t, v in s.items()
    ]
    return f"{label}: " + "; ".join(parts)


def write_run(rows: list[dict[str, Any]], meta: dict[str, Any], out: Path) -> None:
    keys = list(rows[0].keys()) if rows else []
    with (out / "auc.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "run.json").write_text(json.dumps({**meta, "summary": summary(rows)}, indent=1))
    lines = [
        f"# Camera and scene sweep: {meta['label']}",
        "",
        f"Model `{meta['model_id']}`, sampling rule `{meta['rule']}`. ROC-AUC of the reward "
        "(success probability in brackets) per task and cell; `*` marks cells in the held-out "
        "azimuth band of the randomised training scenes; n/a: not both labels. The interval is "
        "the reward's AUC's 95% interval (DeLong, normal approximation).",
        "",
        "| task | cell | az | el | dist | S+F | AUC reward (p) | 95% interval |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        band = "*" if r["heldout_band"] else ""
        lines.append(
            f"| {r['instruction']} | {r['cell']}{band} | {r['azimuth_offset']:+.0f} | "
            f"{r['elevation']:.0f} | {r['distance']:.1f} | {r['successes']}+{r['failures']} | "
            f"{_fmt(r['auc_reward'])} ({_fmt(r['auc_success_probability'])}) | "
            f"{_fmt(r.get('auc_reward_lo95', math.nan))} to "
            f"{_fmt(r.get('auc_reward_hi95', math.nan))} |"
        )
    (out / "auc.md").write_text("\n".join(lines) + "\n")
    heatmap(rows, meta["label"], out / "auc.png")


def heatmap(rows: list[dict[str, Any]], label: str, path: Path) -> None:
    """AUC of the reward over azimuth offset x elevation, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        grid = np.full((len(ELEVATIONS), len(AZIMUTHS)), np.nan)
        for r in rows:
            if r["task"] == task and r["kind"] == "camera":
                i = ELEVATIONS.index(int(r["elevation"]))
                j = AZIMUTHS.index(int(r["azimuth_offset"]))
                grid[i, j] = r["auc_reward"]
        im = ax.imshow(grid, vmin=0.3, vmax=1.0, cmap="RdYlGn", aspect="auto")
        for i in range(len(ELEVATIONS)):
            for j in range(len(AZIMUTHS)):
                v = grid[i, j]
                ax.text(
                    j, i, "x" if math.isnan(v) else f"{v:.2f}", ha="center", va="center", fontsize=7
                )
        ax.set_xticks(range(len(AZIMUTHS)), [f"{a:+d}" for a in AZIMUTHS], fontsize=7)
        ax.set_yticks(range(len(ELEVATIONS)), [f"{e}°" for e in ELEVATIONS], fontsize=7)
        lo, hi = AZIMUTHS.index(30), AZIMUTHS.index(90)
        ax.axvspan(lo + 0.5, hi - 0.5, fill=False, edgecolor="black", linewidth=1.2, linestyle="--")
        ax.set_title(get_task(task).instruction, fontsize=9)
        ax.set_xlabel("azimuth offset from the training camera (°)", fontsize=7)
    axes[0][0].set_ylabel("elevation", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="ROC-AUC of the reward")
    fig.suptitle(
        f"{label}: success-vs-failure AUC by camera (dashed: held-out band; x: not visible)",
        fontsize=9,
    )
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


# ------------------------------------------------------------------------------ report


def read_scores(run: Path) -> dict[str, dict[str, Any]]:
    """A scored run's per-episode scores (the last line per episode id)."""
    meta = json.loads((run / "run.json").read_text())
    out: dict[str, dict[str, Any]] = {}
    for line in (run / "scores.jsonl").read_text().splitlines():
        o = json.loads(line)
        hash_ = meta.get("content_hash")
        if score_matches(o, meta["model_id"], hash_, meta["rule"], meta.get("zoom", 1.0)):
            out[o["id"]] = o
    return out


def mean_scores(runs: Sequence[dict[K, dict[str, Any]]]) -> dict[K, dict[str, Any]]:
    """Per episode scored in every run: the mean reward and mean success probability. Keys
    are the runs' own (episode ids here; (episode id, zoom) in ``zoom_heldout.py``)."""
    common = set(runs[0]).intersection(*runs[1:]) if runs else set()
    out: dict[K, dict[str, Any]] = {}
    for ep in sorted(common):
        ps = [r[ep]["success_probability"] for r in runs]
        out[ep] = {
            "id": ep,
            "reward": float(np.mean([r[ep]["reward"] for r in runs])),
            "success_probability": None if None in ps else float(np.mean(ps)),
        }
    return out


def cmd_combine(args: argparse.Namespace) -> int:
    """A run whose scores are the per-episode means of several scored runs (e.g. one model's
    views at several ``--zoom``s: test-time multi-scale), with its own tables and plot."""
    ds = EpisodeDataset.open(args.data)
    metas = [json.loads((run / "run.json").read_text()) for run in args.runs]
    scored = mean_scores([read_scores(run) for run in args.runs])
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    rows = auc_rows(ds, scored, args.first)
    meta = {
        "first": args.first,
        "model_id": "+".join(sorted({m["model_id"] for m in metas})),
        "rule": "+".join(sorted({m["rule"] for m in metas})),
        "combined": [str(r) for r in args.runs],
        "label": args.label or " + ".join(m["label"] for m in metas),
    }
    write_run(rows, meta, out)
    print(summary_line(rows, meta["label"]))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """One row per model: per task the mean and minimum AUC over the camera cells and the cells
    at the target, the held-out band's mean, the appearance cells' mean, and the camera figures
    of the success probability (recomputed from each run's auc.csv, so older runs get them)."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    table: list[dict[str, Any]] = []
    for run in args.runs:
        meta = json.loads((run / "run.json").read_text())
        auc = run / "auc.csv"
        s = summary(read_auc_csv(auc)) if auc.is_file() else meta["summary"]
        for task, v in s.items():
            table.append({"model": meta["label"], "task": task, **v})
    keys = ["model", "task", "camera_mean", "camera_min", "at_target", "below_target"]
    keys += ["band_mean", "appearance_mean", "cells", "p_camera_mean", "p_camera_min"]
    keys += ["p_at_target", "p_below_target"]
    with (out / "sweep_summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(table)
    lines = [
        "AUC of the reward over the visible camera cells (mean, minimum, cells at the target: "
        "0.90 for drawer and faucet, 0.80 for the cups), the held-out band and the colours + "
        'lighting cells; then the camera cells by the success probability. "Surely below": '
        "camera cells whose AUC's 95% interval lies wholly under the target (below it beyond "
        "the sampling error of the cell's episodes; n/a for runs scored before the intervals).",
        "",
        "| model | task | cameras: mean AUC | min | at target | surely below | held-out band "
        "| colours + lighting | cells | success prob.: mean | min | at target | surely below |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |",
    ]
    for r in table:
        p_at = r.get("p_at_target", math.nan)
        lines.append(
            f"| {r['model']} | {get_task(r['task']).instruction} | {_fmt(r['camera_mean'])} | "
            f"{_fmt(r['camera_min'])} | {_count(r.get('at_target', math.nan))} | "
            f"{_count(r.get('below_target', math.nan))} | "
            f"{_fmt(r['band_mean'])} | {_fmt(r['appearance_mean'])} | {int(r['cells'])} | "
            f"{_fmt(r.get('p_camera_mean', math.nan))} | {_fmt(r.get('p_camera_min', math.nan))} | "
            f"{_count(p_at)} | {_count(r.get('p_below_target', math.nan))} |"
        )
    (out / "sweep_summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="render the sweep's held-out episodes")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--tasks", nargs="+", default=list(TARGET_TASKS))
    c.add_argument("--cells", nargs="*", default=[], help="only these cells (default: all)")
    c.add_argument("--per-class", type=int, default=8, help="successes (and failures) per cell")
    c.add_argument("--workers", type=int, default=max(1, (mp.cpu_count() or 2)))
    c.add_argument(
        "--seed-base",
        type=int,
        default=SEED_BASE,
        help="attempt seeds of cell i are seed-base + i (another base: other fresh episodes)",
    )
    s = sub.add_parser("score", help="score the episodes through a server; AUC tables and plot")
    s.add_argument("--data", type=Path, required=True)
    s.add_argument("--addr", default="127.0.0.1:50051")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--label", default="")
    s.add_argument("--batch", type=int, default=64)
    s.add_argument("--wait", type=float, default=300.0, help="seconds to wait for SERVING")
    s.add_argument(
        "--zoom",
        type=float,
        default=1.0,
        help="send each frame's central ZOOM fraction (test-time magnification; default 1: whole)",
    )
    first_help = (
        "AUCs over each cell's first N successes and N failures only (e.g. 8 on a sweep collected "
        "with --per-class 16: the 8 + 8 sweep's episodes; default: all)"
    )
    s.add_argument("--first", type=int, default=None, metavar="N", help=first_help)
    r = sub.add_parser("report", help="compare scored runs")
    r.add_argument("--runs", type=Path, nargs="+", required=True)
    r.add_argument("--out", type=Path, required=True)
    m = sub.add_parser("combine", help="average the per-episode scores of several scored runs")
    m.add_argument("--data", type=Path, required=True)
    m.add_argument("--runs", type=Path, nargs="+", required=True)
    m.add_argument("--out", type=Path, required=True)
    m.add_argument("--label", default="")
    m.add_argument("--first", type=int, default=None, metavar="N", help=first_help)
    args = ap.parse_args(argv)
    cmds = {"collect": cmd_collect, "score": cmd_score, "combine": cmd_combine}
    return {**cmds, "report": cmd_report}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
