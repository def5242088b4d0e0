"""The experiment grid of `pfdrl compare`: cells (one run each), their directories and result files.

A cell is one ordinary training run: scenario x algorithm (x alpha for pf-maddpg, x aggregation
period for the federated algorithms) x seed. Its run directory is `<out>/<scenario>/<label>/s<seed>`
and holds the usual run.mcap, summary.json and resume.safetensors plus `results.json`: the compact
per-episode results from which the whole report can be rebuilt without the MCAP logs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.atomic import atomic_write
from pfdrl_cli.errors import DataError, UsageError
from pfdrl_cli.learn.algos import algorithm
from pfdrl_cli.rundir import child, is_safe_component, shown

RESULTS_FILE = "results.json"
RESULTS_VERSION = 1


@dataclass(frozen=True)
class Cell:
    scenario: str  # preset name or TOML path
    scenario_label: str  # directory-safe name, e.g. paper-30 or paper-30-h0.5
    users: int | None
    heterogeneity: float | None
    algo: str
    alpha: float | None  # None: the learner default (0.7) or not applicable
    seed: int
    episodes: int
    preset: str
    aggregate_every: int | None = None  # update rounds per federated round; None: the learner's (--learner or preset)

    @property
    def label(self) -> str:
        """`pf-maddpg`, `pf-maddpg-a0.5`, `f-maddpg-agg16`, `pf-maddpg-a0.5-agg16`."""
        label = f"{self.algo}-a{self.alpha:g}" if self.alpha is not None else self.algo
        return label if self.aggregate_every is None else f"{label}-agg{self.aggregate_every}"

    def run_dir(self, out: Path) -> Path:
        """<out>/<scenario label>/<label>/s<seed>, each a safe name, so it stays under `out`."""
        return child(out, self.scenario_label, self.label, f"s{self.seed}", what=f"--out {out}: a cell directory")

    def group_key(self) -> tuple[Any, ...]:
        """Cells that differ only in seed can train as one batched learner."""
        return (self.scenario, self.users, self.heterogeneity, self.algo, self.alpha, self.episodes, self.preset,
                self.aggregate_every)


def expand_grid(*, scenarios: list[tuple[str, str, int | None, float | None]], algos: list[str], seeds: list[int],
                alphas: list[float] | None, episodes: int, preset: str,
                aggregate_every: list[int] | None = None) -> list[Cell]:
    """scenarios: (scenario, label, users, heterogeneity). Alphas multiply the algorithms that mix
    with a fixed alpha (pf-maddpg); aggregation periods the federated ones (not MADDPG)."""
    cells = []
    for sc, label, users, het in scenarios:
        for algo in algos:
            # the registry says which algorithms mix with a fixed alpha and which communicate
            entry = algorithm(algo)
            algo_alphas: list[float | None] = list(alphas) if alphas and entry.sweeps_alpha else [None]
            periods: list[int | None] = list(aggregate_every) if aggregate_every and entry.federated else [None]
            for alpha in algo_alphas:
                for period in periods:
                    for seed in seeds:
                        cells.append(Cell(sc, label, users, het, algo, alpha, seed, episodes, preset, period))
    return cells


def local_returns(log: Any) -> np.ndarray | None:
    """[T, N] each UAV's local return per episode: an episode summary's `local_return`, or for an
    episode logged before that field, the sum from its slots; None when an episode has neither.

    Eq 7 as written gives every UAV the team mean of R_n / R_max - E_n / e_max, so per-UAV returns
    differ only by each UAV's own penalty. The local return drops the team mean: the sum over slots
    of UAV n's own term, R_n / R_max - (E^f_n + E^c_n) / e_max - epsilon_n (what `reward_sharing =
    "local"` pays); the summary sums it in float64 as the simulator computed it, the slots give it
    from the logged float32 rates and energies. Its mean over UAVs equals the team return's (up to
    rounding): it splits the same reward by who earned it (Fig. 3). Per episode, because a run
    resumed across versions or record modes mixes both kinds.
    """
    from pfdrl_cli.sim import physics as ph

    episodes = log.episodes()
    recorded = set(log.recorded_episodes())
    if not episodes or any(not e.get("local_return") and e["episode"] not in recorded for e in episodes):
        return None
    sc = dataclasses.replace(log.scenario, reward_sharing="local")
    out = np.empty((len(episodes), sc.num_uavs))
    for i, e in enumerate(episodes):
        if e.get("local_return"):
            out[i] = e["local_return"]
            continue
        st = log.steps(e["episode"])
        energy = st["energy_flight_j"].astype(np.float64) + st["energy_compute_j"]
        out[i] = ph.reward(st["rate_bps"].astype(np.float64), energy, st["violations"], sc).sum(axis=0)
    return out


def comm_per_episode(episodes: list[dict[str, Any]], metrics: list[dict[str, Any]]) -> list[int]:
    """[T] federated bytes (up and down, all agents) logged with each training episode, from the
    /pfdrl/train rows (`RunLog.train_metrics()`): with --envs E a batch's bytes go with its first
    episode; 0 for an episode without a row. Their sum is the run's total."""
    by_episode = {int(m["episode"]): int(round(float(m.get("comm_bytes", 0.0)))) for m in metrics}
    return [by_episode.get(int(e["episode"]), 0) for e in episodes]


def write_results(run_dir: Path, cell: Cell, episodes: list[dict[str, Any]], wall_s: float,
                  extra: dict[str, Any], local_return: np.ndarray | None = None,
                  evaluations: list[dict[str, Any]] | None = None) -> Path:
    """The compact per-run result file (atomic write); `local_return` [T, N] from `local_returns`;
    `evaluations` (`RunLog.evaluations()`): the greedy curve, `eval_episode` [P] and `eval_return`
    [P, W, N] (`api.eval_arrays`), what the report's headline figures come from."""
    if local_return is not None:
        extra = {**extra, "local_return": [[round(float(x), 6) for x in row] for row in local_return]}
    if evaluations:
        from pfdrl_cli.analysis.api import eval_arrays

        eval_episode, eval_return = eval_arrays(evaluations, len(episodes[0]["return"]) if episodes else 0)
        if len(eval_episode):
            extra = {**extra, "eval_episode": eval_episode.tolist(),
                     "eval_return": [[[round(float(x), 6) for x in world] for world in point] for point in eval_return]}
    data = {
        "version": RESULTS_VERSION,
        "cell": asdict(cell),
        "label": cell.label,
        "wall_s": round(float(wall_s), 3),
        "episode": [int(e["episode"]) for e in episodes],
        "return": [[round(float(x), 6) for x in e["return"]] for e in episodes],
        "avg_rate_bps": [round(float(e["avg_rate_bps"]), 3) for e in episodes],
        "energy_j": [[round(float(x), 3) for x in e["energy_j"]] for e in episodes],
        "violations": [[int(x) for x in e["violations"]] for e in episodes],
        **extra,
    }
    return atomic_write(run_dir / RESULTS_FILE, json.dumps(data, separators=(",", ":")))


@dataclass(frozen=True)
class RunResult:
    cell: Cell
    path: Path
    returns: np.ndarray  # [T, N] per-UAV episode return
    avg_rate_bps: np.ndarray  # [T]
    energy_j: np.ndarray  # [T, N]
    violations: np.ndarray  # [T, N]
    wall_s: float
    alpha_trace: np.ndarray | None  # [T, N] learned alpha (apf-maddpg) when recorded
    local_return: np.ndarray | None = None  # [T, N] per-UAV local return (`local_returns`) when the log holds it
    warmup_episodes: int = 0  # leading training episodes fully inside the learner's warm-up (`_warmup_episodes`)
    eval_episode: np.ndarray | None = None  # [K] training episode of each greedy evaluation, when logged
    eval_return: np.ndarray | None = None  # [K, W, N] per-UAV return on each of the W held-out worlds
    comm_bytes: np.ndarray | None = None  # [T] federated bytes per training episode, when recorded
    scenario: Any = None  # the run's Scenario (parsed and checked on read), when recorded
    learner: dict[str, Any] | None = None  # the run's learner config table, when recorded

    @property
    def aggregate_every(self) -> int | None:
        """Update rounds per federated round: the cell's sweep value, else the run's learner config's."""
        if self.cell.aggregate_every is not None:
            return self.cell.aggregate_every
        v = (self.learner or {}).get("aggregate_every")
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    @property
    def comm_total_bytes(self) -> float | None:
        """The run's federated bytes, up and down, all agents (None: not recorded)."""
        return None if self.comm_bytes is None else float(self.comm_bytes.sum())

    @property
    def curve(self) -> np.ndarray:
        """[T] mean per-UAV return per episode (what the paper's Fig. 2 plots)."""
        return self.returns.mean(axis=1)


def read_results(path: Path) -> RunResult:
    try:
        d = json.loads(path.read_text())
        cell = Cell(**d["cell"])
        for part in (cell.scenario_label, cell.label):  # they name the report's figures and its rows
            if not is_safe_component(part):
                raise ValueError(f"the cell label {shown(part)} is not a safe name")
        returns = np.asarray(d["return"], dtype=np.float64)
        eval_episode = eval_return = None  # the greedy curve, when the run logged one
        if d.get("eval_episode"):
            eval_episode = np.asarray(d["eval_episode"], dtype=np.int64)  # [K]
            eval_return = np.asarray(d["eval_return"], dtype=np.float64)  # [K, W, N]
        res = RunResult(cell=cell, path=path, returns=returns,
                        avg_rate_bps=np.asarray(d["avg_rate_bps"], dtype=np.float64),
                        energy_j=np.asarray(d["energy_j"], dtype=np.float64),
                        violations=_counts(d["violations"]), wall_s=float(d["wall_s"]),
                        alpha_trace=np.asarray(d["alpha"], dtype=np.float64) if d.get("alpha") else None,
                        local_return=(np.asarray(d["local_return"], dtype=np.float64)
                                      if d.get("local_return") else None),
                        warmup_episodes=_warmup_episodes(d, cell), eval_episode=eval_episode, eval_return=eval_return,
                        comm_bytes=_counts(d["comm_bytes"], "comm_bytes") if d.get("comm_bytes") is not None else None,
                        scenario=_scenario(d.get("scenario"), path),
                        learner=d["learner"] if isinstance(d.get("learner"), dict) else None)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(f"{path}: not a pfdrl results file ({type(e).__name__}: {e})") from None
    if returns.ndim != 2 or len(returns) == 0:
        raise DataError(f"{path}: results file holds no episodes")
    if res.local_return is not None and res.local_return.shape != returns.shape:
        raise DataError(f"{path}: local_return has shape {res.local_return.shape}, return {returns.shape}")
    if eval_episode is not None and eval_return is not None and (
            eval_return.ndim != 3 or len(eval_return) != len(eval_episode) or eval_return.shape[2] != returns.shape[1]):
        raise DataError(f"{path}: eval_return has shape {eval_return.shape}, expected "
                        f"[{len(eval_episode)} evaluations, worlds, {returns.shape[1]} UAVs]")
    _check_results(res, path)
    return res


def _scenario(d: Any, path: Path) -> Any:
    """The stored scenario as a validated Scenario (the report plays it for its context), or None."""
    if not isinstance(d, dict):
        return None
    from pfdrl_cli.sim.scenario import scenario_from_dict

    try:
        return scenario_from_dict(d, source=str(path))
    except UsageError as e:
        raise DataError(f"{path}: not a pfdrl results file (its scenario: {e})") from None


def _counts(value: Any, name: str = "violations") -> np.ndarray:
    """Integer counts as int64; a fraction, a negative or NaN is refused (a cast would truncate it silently)."""
    a = np.asarray(value, dtype=np.float64)
    if not (np.isfinite(a).all() and (a == np.round(a)).all() and (a >= 0).all()):
        raise ValueError(f"{name} must be whole counts")
    return a.astype(np.int64)


# The cell's fields as `write_results` stores them (asdict(Cell)): a results file is data, and the
# report sorts by seed, formats alpha and groups by label, so each must be what it claims to be.
_CELL_KINDS: dict[str, tuple[type, ...]] = {
    "scenario": (str,), "scenario_label": (str,), "users": (int, type(None)), "heterogeneity": (int, float, type(None)),
    "algo": (str,), "alpha": (int, float, type(None)), "seed": (int,), "episodes": (int,), "preset": (str,),
    "aggregate_every": (int, type(None)),
}


def _check_results(res: RunResult, path: Path) -> None:
    """Types, shapes and finiteness of everything the report computes with, one line if not."""
    for name, kinds in _CELL_KINDS.items():
        v = getattr(res.cell, name)
        if isinstance(v, bool) or not isinstance(v, kinds) or (isinstance(v, float) and not np.isfinite(v)):
            raise DataError(f"{path}: not a pfdrl results file (cell.{name} is {v!r})")
    from pfdrl_cli.learn.algos import ALGORITHMS

    if res.cell.algo not in ALGORITHMS:  # the report reads the registry's roles of each algorithm
        raise DataError(f"{path}: not a pfdrl results file (cell.algo {shown(res.cell.algo)} is not an algorithm "
                        f"of this pfdrl: {', '.join(ALGORITHMS)})")
    if res.cell.seed < 0 or res.cell.episodes < 1 or (res.cell.aggregate_every is not None
                                                      and res.cell.aggregate_every < 1):
        raise DataError(f"{path}: not a pfdrl results file (cell seed {res.cell.seed}, episodes {res.cell.episodes}, "
                        f"aggregate_every {res.cell.aggregate_every})")
    T, N = res.returns.shape
    arrays = {"return": (res.returns, (T, N)), "avg_rate_bps": (res.avg_rate_bps, (T,)),
              "energy_j": (res.energy_j, (T, N)), "violations": (res.violations, (T, N)),
              "alpha": (res.alpha_trace, (-1, N)), "local_return": (res.local_return, (T, N)),
              "comm_bytes": (res.comm_bytes, (T,)),
              "eval_return": (res.eval_return, None)}  # alpha: one row per train metric logged (-1: any)
    for name, (a, shape) in arrays.items():
        if a is None:
            continue
        if shape is not None and (a.ndim != len(shape)
                                  or any(s not in (-1, n) for s, n in zip(shape, a.shape, strict=True))):
            raise DataError(f"{path}: {name} has shape {list(a.shape)}, expected {list(shape)} (T episodes x N UAVs)")
        if not np.isfinite(a).all():
            raise DataError(f"{path}: {name} holds non-finite values (NaN or inf)")
    if not (np.isfinite(res.wall_s) and res.wall_s >= 0):
        raise DataError(f"{path}: wall_s is {res.wall_s!r}, not a duration")


def _warmup_episodes(d: dict[str, Any], cell: Cell) -> int:
    """The run's training episodes fully inside its warm-up (`metrics.warmup_episodes`), from the
    file's learner config, or for files without one (pfdrl 0.1) the cell's preset run with one
    env per run (compare's default `--envs`). A file without its scenario (not written by
    `pfdrl compare`) has no known episode length: no warm-up is assumed."""
    from pfdrl_cli.analysis.metrics import warmup_episodes
    from pfdrl_cli.learn.config import LearnerConfig

    if "episode_slots" not in d.get("scenario", {}):
        return 0
    learner = d.get("learner") or {}
    steps = learner.get("warmup_steps", LearnerConfig.from_preset(cell.preset).warmup_steps)
    return warmup_episodes(int(steps), int(d["scenario"]["episode_slots"]), int(d.get("num_envs", 1)))


def find_results(paths: list[Path]) -> list[Path]:
    """All results.json files under the given directories (or the files themselves)."""
    found: list[Path] = []
    for p in paths:
        if p.is_file() and p.name == RESULTS_FILE:
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(p.rglob(RESULTS_FILE)))
        elif not p.exists():
            raise UsageError(f"--from {p}: no such file or directory")
    return found
