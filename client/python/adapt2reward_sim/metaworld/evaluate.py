"""``python -m adapt2reward_sim.metaworld.evaluate``: visual-MPC success rates on the paper's
MetaWorld tasks, with rewards from the reward service (``--source server --addr HOST:PORT``),
a random choice (``--source random``) or the simulator's oracle (``--source oracle``).

Results go to ``OUT/trials.jsonl`` (finished trials are skipped on a rerun) and the table to
``OUT/success.md``, ``OUT/success.csv`` and ``OUT/success.png``; the server's model id is
recorded with every trial.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from adapt2reward_client import RewardClient

from ..evaluate import Trial, run_trials, table, trials, write_tables
from ..vmpc import (
    REWARD_FIELDS,
    PlanConfig,
    PlanningEnv,
    RewardSource,
    RolloutPool,
    RolloutPools,
    oracle_reward,
    random_reward,
    server_reward,
)
from .env import MetaWorldTaskEnv
from .tasks import TARGET_TASKS, get_task


def make_env(
    task: str, variant: str, seed: int, trial: int, rollout_threads: int = 1
) -> PlanningEnv:
    env = MetaWorldTaskEnv(task, variant, scene_seed=seed, rollout_threads=rollout_threads)
    env.reset(seed * 10_000 + trial)
    return env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--source", choices=["server", "random", "oracle"], default="server")
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--tasks", nargs="+", default=list(TARGET_TASKS))
    ap.add_argument("--variants", nargs="+", default=["train", "test1", "test2", "test3"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--trials", type=int, default=100, help="trials per task, variant and seed")
    ap.add_argument("--candidates", type=int, default=300)
    ap.add_argument("--cem-iterations", type=int, default=0)
    ap.add_argument(
        "--proposal",
        choices=["uniform", "smooth"],
        default="uniform",
        help="first-round candidates: iid uniform actions, or piecewise-constant (smooth)",
    )
    ap.add_argument(
        "--reward-field",
        choices=list(REWARD_FIELDS),
        default="reward",
        help="what the planner maximises (--source server): the model's reward (by its rule), "
        "the similarity or the success probability",
    )
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--workers",
        type=int,
        default=1,
        help="roll each plan's candidates out in this many worker processes (1: in this one)",
    )
    ap.add_argument(
        "--rollout-threads",
        type=int,
        default=1,
        help="threads of MuJoCo's C rollout of the candidates in this process (batch_rollout)",
    )
    args = ap.parse_args(argv)

    model_id = args.source
    reward: RewardSource
    client: RewardClient | None = None
    frames_per_video, sampling = 4, 1
    if args.source == "server":
        client = RewardClient(args.addr, timeout=600)
        client.wait_for_health(timeout=120)
        info = client.info()
        model_id = info.model_id
        frames_per_video = info.frames_per_trajectory
        sampling = int(info.sampling)
        reward = server_reward(client, args.reward_field)
    elif args.source == "random":
        reward = random_reward(0)
    else:
        reward = oracle_reward()
    cfg = PlanConfig(
        candidates=args.candidates,
        frames=60,
        steps_per_frame=1,
        frames_per_video=frames_per_video,
        sampling=sampling,
        cem_iterations=args.cem_iterations,
        proposal=args.proposal,
        render=args.source == "server",
    )
    todo = trials(args.tasks, args.variants, args.seeds, args.trials)

    def progress(i: int, n: int, r: object) -> None:
        print(f"[{i}/{n}] {r}", file=sys.stderr, flush=True)

    pools = RolloutPools(args.workers)

    def pool_of(t: Trial) -> RolloutPool | None:
        # The workers' environments: the trial's scene (its seed); each plan sends its state.
        scene = functools.partial(MetaWorldTaskEnv, t.task, t.variant, scene_seed=t.seed)
        return pools.get((t.task, t.variant, t.seed), scene)

    try:
        results = run_trials(
            todo,
            functools.partial(make_env, rollout_threads=args.rollout_threads),
            lambda t: get_task(t).instruction,
            reward,
            args.source,
            model_id,
            cfg,
            args.out / "trials.jsonl",
            progress,
            pool_of,
        )
    finally:
        pools.close()
    rows = table(results)
    write_tables(rows, args.out)
    print((args.out / "success.md").read_text())
    if client is not None:
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
