"""Success-rate evaluation of visual MPC: tasks x scene variants x seeds x trials, with a
reward source (the reward service, random, or oracle). Finished trials are appended to a JSONL
file and skipped on a rerun (resumable); the table comes out in the paper's shape (mean and
standard deviation over seeds) as markdown, CSV and a PNG bar chart.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .plots import grouped_bars
from .vmpc import PlanConfig, PlanningEnv, RewardSource, RolloutPool, plan_and_execute


@dataclass(frozen=True)
class Trial:
    task: str
    variant: str
    seed: int
    trial: int

    @property
    def key(self) -> str:
        return f"{self.task}|{self.variant}|{self.seed}|{self.trial}"


@dataclass
class TrialResult:
    task: str
    variant: str
    seed: int
    trial: int
    source: str
    model_id: str
    success: bool
    best_reward: float
    # Fraction of the trial's candidates that succeed (what a random pick gets on average).
    candidate_success_rate: float = float("nan")


def trials(
    tasks: Iterable[str], variants: Iterable[str], seeds: Iterable[int], n: int
) -> list[Trial]:
    return [Trial(t, v, s, i) for t in tasks for v in variants for s in seeds for i in range(n)]


def load_results(path: Path) -> list[TrialResult]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            out.append(TrialResult(**json.loads(line)))
    return out


def run_trials(
    todo: list[Trial],
    make_env: Callable[[str, str, int, int], PlanningEnv],
    instruction_of: Callable[[str], str],
    reward: RewardSource,
    source: str,
    model_id: str,
    cfg: PlanConfig,
    results_path: Path,
    progress: Callable[[int, int, TrialResult], None] | None = None,
    pool_of: Callable[[Trial], RolloutPool | None] | None = None,
) -> list[TrialResult]:
    """Runs the trials not yet in `results_path`, appending each result as it finishes;
    `pool_of` gives a trial's candidates a :class:`RolloutPool` of its scene (or None)."""
    done = {
        Trial(r.task, r.variant, r.seed, r.trial).key
        for r in load_results(results_path)
        if r.source == source
    }
    results_path.parent.mkdir(parents=True, exist_ok=True)
    pending = [t for t in todo if t.key not in done]
    for i, t in enumerate(pending):
        env = make_env(t.task, t.variant, t.seed, t.trial)
        trial_cfg = trial_config(cfg, t)
        pool = pool_of(t) if pool_of is not None else None
        res = plan_and_execute(env, instruction_of(t.task), reward, trial_cfg, pool)
        r = TrialResult(
            t.task,
            t.variant,
            t.seed,
            t.trial,
            source,
            model_id,
            res.success,
            res.best_reward,
            res.candidate_success_rate,
        )
        with results_path.open("a") as f:
            f.write(json.dumps(asdict(r)) + "\n")
        if progress is not None:
            progress(i + 1, len(pending), r)
    return load_results(results_path)


def trial_config(cfg: PlanConfig, t: Trial) -> PlanConfig:
    """The plan configuration of trial `t`: `cfg` with the trial's own seed."""
    return replace(cfg, seed=cfg.seed * 1_000_003 + hash_trial(t))


def hash_trial(t: Trial) -> int:
    """A stable small integer for a trial (Python's hash() is salted per process)."""
    return sum((i + 1) * b for i, b in enumerate(t.key.encode())) % 1_000_003


def _mean_percent(values: list[float]) -> float:
    """Mean of the recorded (non-NaN) fractions, in percent; NaN when none is recorded."""
    known = [v for v in values if not np.isnan(v)]
    return 100.0 * float(np.mean(known)) if known else float("nan")


def table(results: list[TrialResult]) -> list[dict[str, object]]:
    """Success rate (%) per (source, task, variant): mean and std over seeds."""
    per_seed: dict[tuple[str, str, str], dict[int, list[bool]]] = defaultdict(
        lambda: defaultdict(list)
    )
    floor: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    for r in results:
        per_seed[(r.source, r.task, r.variant)][r.seed].append(r.success)
        floor[(r.source, r.task, r.variant)].append(r.candidate_success_rate)
    rows: list[dict[str, object]] = []
    for (source, task, variant), seeds in sorted(per_seed.items()):
        rates = [100.0 * float(np.mean(v)) for v in seeds.values()]
        rows.append(
            {
                "source": source,
                "task": task,
                "variant": variant,
                "seeds": len(rates),
                "trials": sum(len(v) for v in seeds.values()),
                "success_mean": float(np.mean(rates)),
                "success_std": float(np.std(rates)),
                "candidates_success": _mean_percent(floor[(source, task, variant)]),
            }
        )
    return rows


def write_tables(rows: list[dict[str, object]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "success.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()) if rows else ["source"])
        w.writeheader()
        w.writerows(rows)
    lines = [
        "| source | task | variant | seeds | trials | success % (mean ± std) "
        "| candidates' success % |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['source']} | {r['task']} | {r['variant']} | {r['seeds']} | {r['trials']} | "
            f"{r['success_mean']:.1f} ± {r['success_std']:.1f} | {r['candidates_success']:.1f} |"
        )
    (out / "success.md").write_text("\n".join(lines) + "\n")
    bar_chart(rows, out / "success.png")


def bar_chart(rows: list[dict[str, object]], path: Path) -> None:
    """Grouped bars: one group per (task, variant), one bar per source, with std whiskers."""
    groups = sorted({(str(r["task"]), str(r["variant"])) for r in rows})
    sources = sorted({str(r["source"]) for r in rows})
    lookup = {(str(r["task"]), str(r["variant"]), str(r["source"])): r for r in rows}

    def col(s: str, key: str) -> list[float]:
        return [
            float(lookup[(t, v, s)][key]) if (t, v, s) in lookup else float("nan")  # type: ignore[arg-type]
            for t, v in groups
        ]

    grouped_bars(
        [f"{t} [{v}]" for t, v in groups],
        {s: col(s, "success_mean") for s in sources},
        path,
        title="VMPC success rate (%)",
        errors={s: col(s, "success_std") for s in sources},
    )
