"""The interface between a learner and the rest of pfdrl: `Learner`, and the metrics it reports.

`pfdrl_cli.training` (the loop), `pfdrl_cli.evaluation` and the commands use a learner only
through `Learner`; `StackedMaddpg` (learn/maddpg.py) is the implementation for the MADDPG
family, whose algorithms differ only in their aggregation rule (learn/algos/). No torch import
at run time (the tensors are typed only for checkers), so the training loop's module stays light.

Shapes: R runs trained together, each with N agents; E envs per run step together.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

    from pfdrl_cli.learn.config import LearnerConfig

Reduce = Literal["mean", "sum", "last"]


@dataclass(frozen=True)
class Metric:
    """One training metric of one update round: a number per run [R] or per run and agent [R, N].

    `reduce` says how the rounds of an episode combine into the value logged for it on
    /pfdrl/train: their mean (losses), their sum (bytes sent, gradient steps) or the last
    round's value (a parameter such as APF-MADDPG's alpha_n)."""

    value: np.ndarray
    reduce: Reduce = "mean"
    per_agent: bool = True  # [R, N]; False: [R]


Metrics = dict[str, Metric]


class ReplayStore(Protocol):
    """A learner's replay buffer as checkpoints see it (learn/buffer.py's ReplayBuffer)."""

    @property
    def FIELDS(self) -> tuple[str, ...]:  # noqa: N802 (the class constant it reads)
        """The stored fields; `state_dict` holds them as buffer.<field> [R, size, ...]."""

    @property
    def capacity(self) -> int:
        """Transitions each run's ring holds."""

    def state_dict(self, prefix: str = "buffer.") -> dict[str, torch.Tensor]:
        """The filled part of every field and the ring position, as views of the buffer (not copies)."""

    def load_runs(self, ds: Iterable[Any], prefix: str = "buffer.") -> None:
        """Run i's rows from the i-th of `ds`, each a one-run `state_dict` read field by field."""


class Learner(Protocol):
    """R runs of N agents trained as one learner (all arrays carry the run axis first)."""

    config: LearnerConfig
    R: int  # runs
    N: int  # agents per run
    episode_slots: int  # T, which time_input slot measures the slot against (0: not given)

    @property
    def buffer(self) -> ReplayStore:
        """The replay buffer (checkpoints hold its fields per run)."""

    def begin_episode(self, episode: int) -> None:
        """Called before each training episode's first `act`, with its 0-based index (the first of
        the E episodes stepped together); schedules that follow the episode read it here."""

    def warming_up(self, env_steps: int) -> bool:
        """True while actions should be uniform random."""

    def act(self, obs: np.ndarray, noise_std: float = 0.0,
            generator: np.random.Generator | Sequence[np.random.Generator] | None = None,
            *, uniform: bool = False, slot: int | None = None) -> np.ndarray:
        """Actions [R, E, N, 2] float32 in [-1, 1] for obs [R, E, N, obs_dim] at episode slot `slot`."""

    def observe(self, state: np.ndarray, action: np.ndarray, reward: np.ndarray, next_state: np.ndarray,
                terminated: np.ndarray, truncated: np.ndarray | None = None, hover: np.ndarray | None = None,
                next_hover: np.ndarray | None = None, slot: int | None = None) -> None:
        """Store E transitions per run: [R, E, S], [R, E, N, 2], [R, E, N], [R, E, S], [R, E], [R, E];
        `slot`: the episode slot of `state`."""

    def maybe_update(self, env_steps: int) -> Metrics | None:
        """An update round if the cadence calls for one at `env_steps`; its metrics, else None."""

    def empty_metrics(self) -> Metrics:
        """The metrics of an episode without update rounds: the names `maybe_update` returns, means
        NaN, sums 0, last values as they are now (so every logged episode has the same names)."""

    def state_dict(self, include_buffer: bool = False) -> dict[str, torch.Tensor]:
        """Everything needed to continue exactly, as flat names -> CPU tensors (safetensors)."""

    def load_state_dict(self, sd: Mapping[str, torch.Tensor]) -> None:
        """Restore what `state_dict` wrote, bit for bit."""

    def per_run(self, key: str) -> bool:
        """Whether state-dict entry `key` holds one row per run (a leading [R] axis): a run's own
        checkpoint is its rows of these and the others as they are, and R runs' checkpoints stack
        along it."""

    def check_finite(self) -> str | None:
        """The name of the first parameter or state tensor holding NaN or inf, or None."""
