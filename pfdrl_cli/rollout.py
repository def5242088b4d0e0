"""Policy rollouts that feed the log: E episodes stepped together, each logged as its own episode.

Used by `pfdrl evaluate` for the baselines and (with a torch actor wrapped as `policy_fn`) for
learned policies. Episode i of a run (counting from 0) always gets the i-th env seed spawned from
`np.random.SeedSequence(seed)` -- the same seeds `UavMecEnv(scenario, E, seed).reset()` draws
batch after batch -- so an episode's world does not depend on how many envs run in parallel.
Library code: it yields events and never prints.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from pfdrl_cli.record.schema import episode_summary, summary_row
from pfdrl_cli.record.writer import EpisodeBuffer, RunWriter
from pfdrl_cli.sim import Scenario, UavMecEnv, spawn_env_seeds

# policy_fn(obs [E, N, obs_dim], t) -> actions [E, N, 2]: t is the slot (0-based) the action is for,
# which only time-aware policies (a learner with time_input slot) read
PolicyFn = Callable[[np.ndarray, int], np.ndarray]

# The standard evaluation worlds: world i is episode i of run seed EVAL_SEED, far from the seeds
# training runs use (0, 1, 2, ...), so no policy has trained on them. Every measurement that
# compares policies on "the evaluation worlds" (the headroom ladder, evaluate, greedy curves)
# takes its worlds from here.
EVAL_SEED = 1_000_000
DEFAULT_EVAL_WORLDS = 16  # W: how many of them `train --eval-worlds` and `evaluate --episodes` take by default
DEFAULT_EVAL_ENVS = 16  # worlds stepped together (evaluate's --envs default, training's greedy evaluations)


def episode_seeds(seed: int, first_episode: int, episodes: int) -> np.ndarray:
    """Env seeds of episodes first_episode .. first_episode + episodes - 1 of run `seed`."""
    return spawn_env_seeds(np.random.SeedSequence(int(seed)), first_episode + episodes)[first_episode:]


def run_policy_episodes(
    scenario: Scenario,
    policy_fn: PolicyFn,
    *,
    episodes: int,
    num_envs: int,
    seed: int,
    writer: RunWriter | None,
    phase: str = "eval",
    first_episode: int = 0,
    trained_episodes: int | None = None,
) -> Iterator[dict[str, Any]]:
    """Roll `policy_fn(obs [E, N, obs_dim], t) -> actions [E, N, 2]` out for `episodes` episodes.

    `trained_episodes` K: the rollout is a greedy evaluation during training, logged as the
    evaluations after K training episodes (episode i is world i: `EpisodeBuffer.begin`).

    Actions are cast to float32 before `env.step` (the log's exactness contract). Yields one event
    per batch of concurrent episodes: {"kind": "batch", "done", "total", "summaries", "wall_s"};
    each summary is the dict `RunWriter.write_episodes` returns (computed the same way when
    `writer` is None).
    """
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    if num_envs < 1:
        raise ValueError("num_envs must be >= 1")
    seeds = episode_seeds(seed, first_episode, episodes)
    sc = scenario
    done = 0
    envs: dict[int, tuple[UavMecEnv, EpisodeBuffer]] = {}
    while done < episodes:
        E = min(num_envs, episodes - done)
        if E not in envs:  # at most two sizes: full batches and the remainder
            envs[E] = (UavMecEnv(sc, E, seed=seed), EpisodeBuffer(sc, E))
        env, buf = envs[E]
        batch_seeds = seeds[done : done + E]
        numbers = np.arange(first_episode + done, first_episode + done + E, dtype=np.int64)
        t0 = time.perf_counter()
        obs = env.reset(env_seeds=batch_seeds)
        buf.begin(numbers, batch_seeds, phase, env.uav_xy, env.user_xy, trained_episodes=trained_episodes)
        for t in range(sc.episode_slots):
            action = np.asarray(policy_fn(obs, t), dtype=np.float32)
            obs, reward, _, info = env.step(action)
            buf.add(action, reward, info, env.uav_xy, env.user_xy)
        wall_s = time.perf_counter() - t0
        if writer is not None:
            summaries = writer.write_episodes(buf, wall_s)
        else:
            summaries = [_summary(buf, e, wall_s) for e in range(E)]
        done += E
        yield {"kind": "batch", "done": done, "total": episodes, "summaries": summaries, "wall_s": wall_s}


def _summary(buf: EpisodeBuffer, e: int, wall_s: float) -> dict[str, Any]:
    T = buf.t
    s = episode_summary(
        buf.reward[:T, e],
        buf.rate_bps[:T, e],
        buf.energy_flight_j[:T, e],
        buf.energy_compute_j[:T, e],
        buf.violations[:T, e],
        buf.scenario,
    )
    return summary_row(int(buf.episodes[e]), buf.phase, int(buf.env_seeds[e]), s, wall_s, T, False)


def aggregate(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over episodes: the numbers `evaluate` reports (per-UAV return, 6a, energy, violations)."""
    ret = np.asarray([s["return"] for s in summaries], dtype=np.float64)  # [K, N]
    energy = np.asarray([s["energy_j"] for s in summaries], dtype=np.float64)
    viol = np.asarray([s["violations"] for s in summaries], dtype=np.float64)
    return {
        "episodes": len(summaries),
        "mean_return": float(ret.mean()),  # mean over episodes and UAVs of the per-UAV return
        "per_uav_return": ret.mean(axis=0).tolist(),
        "std_return": float(ret.mean(axis=1).std()),
        "avg_rate_bps": float(np.mean([s["avg_rate_bps"] for s in summaries])),
        "energy_j": float(energy.sum(axis=1).mean()),  # all UAVs, per episode
        "per_uav_energy_j": energy.mean(axis=0).tolist(),
        "violations": float(viol.sum(axis=1).mean()),  # all UAVs, per episode
    }
