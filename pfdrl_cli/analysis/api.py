"""Open a run or log and get numpy arrays, without knowing MCAP (docs/analysis.md).

    from pfdrl_cli.analysis import load_run
    run = load_run("runs/paper-45-pf-maddpg-s0-...")
    run.curve                      # [K] mean per-UAV return per episode
    run.summaries["return"]        # [K, N]
    run.slots("uav_xy")            # [K_recorded, T, N, 2] metres
    run.train["critic_loss"]       # [K, N]: every metric the learner logged, by name
    run.checkpoint()               # latest checkpoint as {name: np.ndarray}
    run.eval_episode, run.eval_return  # [P] training episodes of the greedy evaluations, [P, W, N] returns
    run.eval_curve                 # [P] their mean per-UAV return (the greedy learning curve)

Shapes: K episodes (in episode order), T slots, N UAVs, M users, P greedy evaluations of W
worlds each. Only episodes whose every slot was recorded appear in `slots` (`run.recorded_episodes`
lists them; a greedy evaluation's slots are `run.episode_slots(k)` of its episode number).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.errors import UsageError
from pfdrl_cli.sim import Scenario

SLOT_FIELDS = ("uav_xy", "user_xy", "action", "reward", "rate_bps", "served", "energy_flight_j",
               "energy_compute_j", "violations")
SUMMARY_FIELDS = ("return", "avg_rate_bps", "energy_j", "violations", "env_seed", "wall_s")


@dataclass
class Run:
    path: Path
    scenario: Scenario
    metadata: dict[str, Any]
    episodes: np.ndarray  # [K] episode numbers
    summaries: dict[str, np.ndarray]  # field -> [K, ...]
    # metric -> [K_train] (a number per episode) or [K_train, N] (one per agent), whatever the
    # learner logged on /pfdrl/train (NaN where a segment did not log it); train["episode"] gives their episodes
    train: dict[str, np.ndarray]
    recorded_episodes: list[int]
    truncated: bool
    _log: Any = field(repr=False, default=None)
    # the greedy evaluations during training (`train --eval-every`), complete points only: [P] the
    # training episodes each followed, [P, W, N] per-UAV return on each standard evaluation world
    eval_episode: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    eval_return: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))

    @property
    def curve(self) -> np.ndarray:
        """[K] mean per-UAV episode return (the learning curve of Fig. 2)."""
        return self.summaries["return"].mean(axis=1)

    @property
    def eval_curve(self) -> np.ndarray:
        """[P] mean per-UAV return of each greedy evaluation over its worlds (the greedy learning curve)."""
        return self.eval_return.mean(axis=(1, 2)) if self.eval_return.size else np.zeros(0)

    def slots(self, name: str, episodes: list[int] | None = None) -> np.ndarray:
        """One slot field stacked over episodes: [K_recorded, T, ...] (positions in metres)."""
        if name not in SLOT_FIELDS:
            raise UsageError(f"unknown slot field '{name}' (fields: {', '.join(SLOT_FIELDS)})")
        eps = self.recorded_episodes if episodes is None else episodes
        if not eps:
            raise UsageError(f"{self.path}: no episode has recorded slots (recorded with --record summary?)")
        return np.stack([self._log.steps(k)[name] for k in eps])

    def episode_slots(self, episode: int) -> dict[str, np.ndarray]:
        """Every slot field of one episode, each [T, ...]."""
        return {k: v for k, v in self._log.steps(episode).items() if k in SLOT_FIELDS}

    @property
    def checkpoints(self) -> list[str]:
        return list(self._log.checkpoint_names())

    def checkpoint(self, name: str | None = None) -> dict[str, np.ndarray]:
        """A checkpoint's tensors as numpy arrays (latest by default), loaded via safetensors only."""
        from pfdrl_cli.evaluation import latest_checkpoint

        names = self.checkpoints
        if not names:
            raise UsageError(f"{self.path}: holds no checkpoint")
        pick = name or latest_checkpoint(names) or names[-1]
        if pick not in names:
            raise UsageError(f"{self.path}: no checkpoint '{pick}' (available: {', '.join(names)})")
        arrays, _ = self._log.load_checkpoint(pick)
        return arrays


def _train_arrays(rows: list[dict[str, Any]], num_uavs: int) -> dict[str, np.ndarray]:
    """/pfdrl/train rows -> one array per metric name (the names of all rows, in first-seen order)."""
    names = list(dict.fromkeys(k for m in rows for k in m))
    out = {}
    for k in names:
        per_agent = any(isinstance(m.get(k), list) for m in rows)
        missing = [np.nan] * num_uavs if per_agent else np.nan
        out[k] = np.asarray([m.get(k, missing) for m in rows], dtype=np.int64 if k == "episode" else np.float64)
    return out


def eval_arrays(evaluations: list[dict[str, Any]], num_uavs: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy evaluations (`RunLog.evaluations()`) -> ([P] training episodes, [P, W, N] returns),
    in training-episode order: W is the run's count of worlds (the largest world + 1), and a point
    that lacks one of them (its log cut in the middle of it) is left out."""
    points: dict[int, dict[int, list[float]]] = {}
    for e in evaluations:
        points.setdefault(int(e["trained_episodes"]), {})[int(e["world"])] = e["return"]
    W = 1 + max((w for p in points.values() for w in p), default=-1)
    full = sorted(k for k, p in points.items() if W and len(p) == W and all(w in p for w in range(W)))
    episode = np.asarray(full, dtype=np.int64)
    returns = np.asarray([[points[k][w] for w in range(W)] for k in full], dtype=np.float64).reshape(len(full), W,
                                                                                                    num_uavs)
    return episode, returns


def load_run(path: str | Path) -> Run:
    """A run directory (all its log segments) or one .mcap file, as numpy arrays."""
    from pfdrl_cli.record import open_log

    log = open_log(path)
    eps = log.episodes()
    summaries = {k: np.asarray([e[k] for e in eps]) for k in SUMMARY_FIELDS} if eps else \
        {k: np.zeros((0,)) for k in SUMMARY_FIELDS}
    N = log.scenario.num_uavs  # local_return [K, N]: NaN for the episodes of logs written before the field
    summaries["local_return"] = np.array([e["local_return"] or [np.nan] * N for e in eps], dtype=np.float64) \
        if eps else np.zeros((0, N))
    train = _train_arrays(log.train_metrics(), log.scenario.num_uavs)
    eval_episode, eval_return = eval_arrays(log.evaluations(), log.scenario.num_uavs)
    return Run(path=Path(path), scenario=log.scenario, metadata=log.metadata,
               episodes=np.asarray([e["episode"] for e in eps], dtype=np.int64), summaries=summaries, train=train,
               recorded_episodes=log.recorded_episodes(), truncated=log.truncated, _log=log,
               eval_episode=eval_episode, eval_return=eval_return)
