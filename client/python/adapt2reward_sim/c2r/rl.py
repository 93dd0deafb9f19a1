"""``python -m adapt2reward_sim.c2r.rl``: Concept2Robot's reinforcement learning on one task,
with rewards from the reward service, the task's hand-crafted reward, or random.

As in Concept2Robot's code, an episode is one decision: the policy sees the initial state and
outputs one goal action, the trajectory generator rolls it out open-loop (49 steps, one frame
each), and the reward is asked once, of the whole video. Its "DDPG" is therefore a contextual
bandit: the critic regresses Q(state, action) onto the episode reward, the actor follows the
critic's action gradient, actions are explored with Gaussian noise (0.5 decaying to 0.2) and
replayed from a buffer. Here, unlike its released code, the cross-entropy method really picks
the actions: CEM searches the critic around the actor's action (64 samples, 10 % elite, 3
iterations) before exploration noise is added; ``--no-cem`` turns it off for the ablation.

The state is the grasp point's start and the task objects' initial positions (``C2REnv.
observation``); one policy per task, as Concept2Robot trains them. Episodes run in batches of
``--batch`` environments (one worker process per core); each batch's videos go to the server in
one ``ScoreTrajectories`` call, with only the frames the model samples rendered. A run writes
``run.json`` (the model id among its settings), ``episodes.jsonl``, a checkpoint after every
batch (``--resume`` continues from it), ``curve.png`` and, after the budget, ``eval.json``: the
success rate over ``--eval-trials`` fresh seeds with the greedy policy.

Example (from ``client/python``; a server on 127.0.0.1:50051)::

    python -m adapt2reward_sim.c2r.rl --task push_box_left_to_right --reward server \\
        --episodes 512 --out runs/c2r-rl/push_box_left_to_right-server
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from adapt2reward_client import RewardClient
from adapt2reward_client.sampling import FrameSampling, sample_indices

from ..plots import moving_average_curves
from .env import FRAMES, C2REnv
from .nets import MLP, Adam
from .tasks import get_task
from .variants import VARIANTS

_T = TypeVar("_T")

REWARDS = ("server", "handcrafted", "random")


@dataclass
class RLConfig:
    episodes: int = 512
    batch: int = 16
    warmup: int = 64
    """Episodes of uniform random actions before the policy acts."""
    updates_per_batch: int = 32
    minibatch: int = 64
    actor_lr: float = 1e-3
    critic_lr: float = 3e-3
    hidden: int = 64
    noise_start: float = 0.5
    noise_end: float = 0.2
    cem: bool = True
    cem_samples: int = 64
    cem_elite: float = 0.1
    cem_iters: int = 3
    cem_std: float = 0.3
    seed: int = 0


class Agent:
    """The one-step actor-critic with CEM over the critic."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: RLConfig) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        h = cfg.hidden
        self.actor = MLP((obs_dim, h, h, act_dim), squash=True, seed=cfg.seed)
        self.critic = MLP((obs_dim + act_dim, h, h, 1), seed=cfg.seed + 1)
        self.actor_opt = Adam(cfg.actor_lr)
        self.critic_opt = Adam(cfg.critic_lr)

    def q(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return self.critic(np.concatenate([obs, act], axis=-1))[..., 0]

    def cem(self, obs: np.ndarray, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The action CEM finds around ``start`` by the critic (the best sample seen)."""
        c = self.cfg
        mean, std = start.copy(), np.full(self.act_dim, c.cem_std)
        best, best_q = start.copy(), float(self.q(obs[None], start[None])[0])
        n_elite = max(1, round(c.cem_elite * c.cem_samples))
        for _ in range(c.cem_iters):
            samples = np.clip(
                mean + std * rng.standard_normal((c.cem_samples, self.act_dim)), -1, 1
            )
            qs = self.q(np.repeat(obs[None], c.cem_samples, 0), samples)
            elite = samples[np.argsort(qs)[-n_elite:]]
            if qs.max() > best_q:
                best_q, best = float(qs.max()), samples[int(np.argmax(qs))].copy()
            mean, std = elite.mean(0), elite.std(0) + 1e-3
        return best

    def act(self, obs: np.ndarray, rng: np.random.Generator, noise: float, cem: bool) -> np.ndarray:
        a = self.actor(obs[None])[0]
        if cem:
            a = self.cem(obs, a, rng)
        if noise > 0:
            a = a + noise * rng.standard_normal(self.act_dim)
        return np.clip(a, -1, 1)

    def update(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, rng: np.random.Generator
    ) -> float:
        """``updates_per_batch`` critic and actor steps on minibatches of the replay; returns the
        last critic loss."""
        c = self.cfg
        loss = 0.0
        for _ in range(c.updates_per_batch):
            idx = rng.integers(0, len(obs), min(c.minibatch, len(obs)))
            o, a, r = obs[idx], act[idx], rew[idx]
            q, acts = self.critic.forward(np.concatenate([o, a], axis=1))
            err = q[:, 0] - r
            loss = float(np.mean(err**2))
            grads, _ = self.critic.backward(acts, (2.0 * err / len(idx))[:, None])
            self.critic_opt.step(self.critic.params, grads)
            # Actor: ascend Q(o, pi(o)) through the critic's action gradient.
            pa, pacts = self.actor.forward(o)
            _, cacts = self.critic.forward(np.concatenate([o, pa], axis=1))
            _, g_in = self.critic.backward(cacts, np.full((len(idx), 1), -1.0 / len(idx)))
            agrads, _ = self.actor.backward(pacts, g_in[:, self.obs_dim :])
            self.actor_opt.step(self.actor.params, agrads)
        return loss

    def state(self) -> dict[str, np.ndarray]:
        out = {f"actor_{k}": v for k, v in self.actor.state().items()}
        out.update({f"critic_{k}": v for k, v in self.critic.state().items()})
        return out

    def load(self, state: dict[str, np.ndarray]) -> None:
        self.actor.load({k[6:]: v for k, v in state.items() if k.startswith("actor_")})
        self.critic.load({k[7:]: v for k, v in state.items() if k.startswith("critic_")})


# ---- environments in worker processes --------------------------------------------------------

_TASK: tuple[str, str] = ("", "")
_ENVS: dict[int, C2REnv] = {}
"""The worker's environments, one per slot of a batch that this worker holds."""


def _init(task: str, variant: str) -> None:
    global _TASK
    _TASK = (task, variant)


def _env(slot: int) -> C2REnv:
    if slot not in _ENVS:
        _ENVS[slot] = C2REnv(*_TASK)
    return _ENVS[slot]


def _observe(slot: int, seed: int) -> np.ndarray:
    env = _env(slot)
    env.reset(seed)
    return env.observation()


def _rollout(
    slot: int, seed: int, action: np.ndarray, steps: tuple[int, ...]
) -> tuple[bool, float, np.ndarray | None]:
    """(success, dense progress, frames) of the goal action from seed's initial state. The
    slot's env was reset to that seed when it was observed (resets are history-independent,
    so a fresh one is the same state); only if it was not, it is reset here."""
    env = _env(slot)
    if env.seed != seed or env.ran:
        env.reset(seed)
    ep = env.run(action, steps)
    return ep.success, ep.outcome.progress, ep.frames


def _resets() -> int:
    return sum(e.resets for e in _ENVS.values())


class EnvPool:
    """``workers`` processes holding the task's envs. Episode ``i`` of a batch lives in worker
    ``i % workers``, slot ``i // workers``, from its observation to its rollout, so that each
    episode's scene is built once (a reset, about 60 ms, is most of an unrendered episode)."""

    def __init__(self, task: str, variant: str, workers: int) -> None:
        self.task, self.variant = task, variant
        ctx = mp.get_context("spawn")
        self._pools = [ctx.Pool(1, _init, (task, variant)) for _ in range(max(1, workers))]

    def _map(self, fn: Callable[..., _T], args: Sequence[tuple[object, ...]]) -> list[_T]:
        w = len(self._pools)
        jobs = [self._pools[i % w].apply_async(fn, (i // w, *a)) for i, a in enumerate(args)]
        return [j.get() for j in jobs]

    def observe(self, seeds: Sequence[int]) -> np.ndarray:
        """The observations of ``seeds`` (at most one batch: each holds an env per slot)."""
        return np.stack(self._map(_observe, [(s,) for s in seeds]))

    def rollout(
        self, seeds: Sequence[int], actions: np.ndarray, steps: tuple[int, ...]
    ) -> list[tuple[bool, float, np.ndarray | None]]:
        """The episodes of ``seeds`` (as last observed, in the same order) with ``actions``."""
        args = [(s, a, steps) for s, a in zip(seeds, actions, strict=True)]
        return self._map(_rollout, args)

    def resets(self) -> int:
        """Scenes built in all workers so far."""
        return sum(p.apply(_resets) for p in self._pools)

    def close(self) -> None:
        for pool in self._pools:
            pool.terminate()
            pool.join()


# ---- rewards ---------------------------------------------------------------------------------

RewardFn = Callable[[str, list[tuple[bool, float, np.ndarray | None]]], np.ndarray]


def server_rewards(client: RewardClient, field: str) -> RewardFn:
    """One ``ScoreTrajectories`` per batch: the success probability where the model has
    failure prompts for the instruction (``field="success_probability"``), else the reward."""

    def fn(instruction: str, results: list[tuple[bool, float, np.ndarray | None]]) -> np.ndarray:
        videos = [r[2] for r in results]
        if any(v is None for v in videos):
            raise RuntimeError("server rewards need rendered frames")
        scores = client.score(instruction, videos, sample=False)  # type: ignore[arg-type]
        return np.array([s.field(field) for s in scores])

    return fn


def handcrafted_rewards(
    instruction: str, results: list[tuple[bool, float, np.ndarray | None]]
) -> np.ndarray:
    """The task's binary success criterion, as the paper's "manually crafted reward"."""
    return np.array([1.0 if r[0] else 0.0 for r in results])


def random_rewards(seed: int) -> RewardFn:
    rng = np.random.default_rng([seed, 99])

    def fn(instruction: str, results: list[tuple[bool, float, np.ndarray | None]]) -> np.ndarray:
        return rng.uniform(0.0, 1.0, len(results))

    return fn


# ---- the loop --------------------------------------------------------------------------------


def train_seed(cfg: RLConfig, episode: int) -> int:
    return cfg.seed * 10_000_019 + episode


def eval_seed(cfg: RLConfig, trial: int) -> int:
    # Disjoint from every training seed (those are below 2**40 for any sane budget).
    return (1 << 40) + cfg.seed * 100_003 + trial


def run(
    out: Path,
    pool: EnvPool,
    reward_name: str,
    reward: RewardFn,
    cfg: RLConfig,
    model_id: str,
    frame_steps: tuple[int, ...],
    eval_trials: int = 50,
    resume: bool = False,
    log: Callable[[str], None] | None = None,
    server: RewardFn | None = None,
) -> dict[str, object]:
    """Trains for ``cfg.episodes`` episodes (resuming from ``out`` when asked), then evaluates;
    returns the evaluation summary (also written to ``out/eval.json``). With ``server``, every
    batch is also scored by the reward service and its rewards logged beside the ones learnt
    from (``reward`` is ignored when ``reward_name`` is ``server``: ``server`` is the reward)."""
    if reward_name == "server":
        if server is None:
            raise ValueError("reward 'server' needs a server scorer")
        reward = server
    out.mkdir(parents=True, exist_ok=True)
    spec = get_task(pool.task)
    agent = Agent(C2REnv.observation_dim, C2REnv.action_dim, cfg)
    rng = np.random.default_rng([cfg.seed, 5])
    obs_l: list[np.ndarray] = []
    act_l: list[np.ndarray] = []
    rew_l: list[float] = []
    succ_l: list[bool] = []
    ckpt = out / "checkpoint.npz"
    meta = {
        "task": spec.key,
        "instruction": spec.instruction,
        "variant": pool.variant,
        "reward": reward_name,
        "model_id": model_id,
        "config": asdict(cfg),
        "frame_steps": list(frame_steps),
    }
    if resume and ckpt.is_file():
        z = np.load(ckpt, allow_pickle=False)
        agent.load({k: z[k] for k in z.files if k.startswith(("actor_", "critic_"))})
        obs_l, act_l = list(z["obs"]), list(z["act"])
        rew_l, succ_l = [float(v) for v in z["rew"]], [bool(v) for v in z["succ"]]
        rng = np.random.default_rng([cfg.seed, 5, len(rew_l)])
    else:
        (out / "episodes.jsonl").write_text("")
    (out / "run.json").write_text(json.dumps(meta, indent=1) + "\n")
    t0 = time.perf_counter()
    while len(rew_l) < cfg.episodes:
        start = len(rew_l)
        seeds = [train_seed(cfg, start + i) for i in range(min(cfg.batch, cfg.episodes - start))]
        obs = pool.observe(seeds)
        frac = start / max(1, cfg.episodes)
        noise = cfg.noise_start + (cfg.noise_end - cfg.noise_start) * frac
        if start < cfg.warmup:
            acts = rng.uniform(-1, 1, (len(seeds), C2REnv.action_dim))
        else:
            acts = np.stack([agent.act(o, rng, noise, cfg.cem) for o in obs])
        results = pool.rollout(seeds, acts, frame_steps if server is not None else ())
        rews = reward(spec.instruction, results)
        srv = (
            rews if reward_name == "server" or server is None else server(spec.instruction, results)
        )
        with (out / "episodes.jsonl").open("a") as f:
            for i, (s, a, r, res) in enumerate(zip(seeds, acts, rews, results, strict=True)):
                row = {
                    "episode": start + i,
                    "seed": s,
                    "reward": float(r),
                    "success": res[0],
                    "progress": round(float(res[1]), 4),
                    "action": [round(float(v), 4) for v in a],
                }
                if server is not None:
                    row["server_reward"] = float(srv[i])
                f.write(json.dumps(row) + "\n")
        obs_l += list(obs)
        act_l += list(acts)
        rew_l += [float(v) for v in rews]
        succ_l += [r[0] for r in results]
        loss = float("nan")
        if len(rew_l) >= min(cfg.warmup, cfg.episodes):
            loss = agent.update(np.stack(obs_l), np.stack(act_l), np.array(rew_l), rng)
        np.savez(
            ckpt.with_suffix(".tmp.npz"),
            obs=np.stack(obs_l),
            act=np.stack(act_l),
            rew=np.array(rew_l),
            succ=np.array(succ_l),
            **agent.state(),
        )
        ckpt.with_suffix(".tmp.npz").replace(ckpt)
        if log:
            recent = succ_l[-4 * cfg.batch :]
            log(
                f"[{len(rew_l)}/{cfg.episodes}] reward {np.mean(rews):.3f} success "
                f"{100 * np.mean(recent):.0f}% (last {len(recent)}) critic loss {loss:.4f} "
                f"{time.perf_counter() - t0:.0f}s"
            )
    curve(
        np.array(rew_l), np.array(succ_l), out / "curve.png", f"{spec.instruction} ({reward_name})"
    )
    summary = evaluate(agent, pool, cfg, eval_trials, rng)
    summary.update(meta)
    summary["train_seconds"] = round(time.perf_counter() - t0, 1)
    summary["train_success_rate"] = float(np.mean(succ_l))
    (out / "eval.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def evaluate(
    agent: Agent, pool: EnvPool, cfg: RLConfig, trials: int, rng: np.random.Generator
) -> dict[str, object]:
    """Success rate of the greedy policy (CEM as configured, no noise) on fresh seeds."""
    succ: list[bool] = []
    for start in range(0, trials, cfg.batch):
        seeds = [eval_seed(cfg, i) for i in range(start, min(trials, start + cfg.batch))]
        obs = pool.observe(seeds)
        acts = np.stack([agent.act(o, rng, 0.0, cfg.cem) for o in obs])
        succ += [r[0] for r in pool.rollout(seeds, acts, ())]
    return {"eval_trials": trials, "eval_success_rate": float(np.mean(succ)) if succ else 0.0}


def curve(rew: np.ndarray, succ: np.ndarray, path: Path, title: str) -> None:
    """The learning curve: reward and success (moving averages over 32 episodes)."""
    series = {"reward": rew.tolist(), "success (criterion)": succ.astype(float).tolist()}
    moving_average_curves(series, path, title=title)


def model_frame_steps(client: RewardClient) -> tuple[str, tuple[int, ...]]:
    """The served model's id and the trajectory steps (1-based) whose frames it samples from a
    49-frame episode."""
    info = client.info()
    rule = (
        info.sampling
        if info.sampling != FrameSampling.UNSPECIFIED
        else FrameSampling.SEGMENT_MIDDLE
    )
    idx = sample_indices(rule, FRAMES, info.frames_per_trajectory)
    return info.model_id, tuple(i + 1 for i in idx)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", required=True)
    ap.add_argument("--variant", default="train", choices=VARIANTS)
    ap.add_argument("--reward", default="server", choices=REWARDS)
    ap.add_argument(
        "--field", default="success_probability", choices=("success_probability", "reward")
    )
    ap.add_argument(
        "--server",
        default=None,
        help="address of the reward service (needed for --reward server; with another reward "
        "its scores are logged beside it)",
    )
    ap.add_argument("--token", default=None)
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--warmup", type=int, default=64)
    ap.add_argument("--no-cem", action="store_true")
    ap.add_argument("--eval-trials", type=int, default=50)
    ap.add_argument("--workers", type=int, default=max(1, mp.cpu_count() or 2))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args(argv)
    cfg = RLConfig(
        episodes=args.episodes,
        batch=args.batch,
        warmup=args.warmup,
        cem=not args.no_cem,
        seed=args.seed,
    )
    task = get_task(args.task).key
    client = None
    model_id, steps = "", ()
    server: RewardFn | None = None
    if args.reward == "server" and args.server is None:
        ap.error("--reward server needs --server ADDRESS")
    if args.server is not None:
        client = RewardClient(args.server, token=args.token)
        model_id, steps = model_frame_steps(client)
        server = server_rewards(client, args.field)
    reward = handcrafted_rewards if args.reward == "handcrafted" else random_rewards(args.seed)
    pool = EnvPool(task, args.variant, args.workers)
    try:
        summary = run(
            args.out,
            pool,
            args.reward,
            reward,
            cfg,
            model_id,
            steps,
            args.eval_trials,
            args.resume,
            log=lambda m: print(m, file=sys.stderr, flush=True),
            server=server,
        )
    finally:
        pool.close()
        if client is not None:
            client.close()
    print(json.dumps({k: summary[k] for k in ("task", "variant", "reward", "eval_success_rate")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
