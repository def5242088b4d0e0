"""The training loop: R independent runs stepped as one batched simulator and one stacked learner.

`train(spec)` is a generator of progress events; it never prints. Each run r has its own seed,
its own episode seeds (`SeedSequence(seed).spawn`), its own exploration-noise Generator, its own
run directory and MCAP log; the runs share only the batched arrays (R x E environments in one
`UavMecEnv`, parameters [R * N, ...] in one `Learner`, pfdrl_cli/learn/protocol.py; the
MADDPG family's `StackedMaddpg`). Federated aggregation stays within
a run. With R = 1 this is an ordinary `pfdrl train`.

Per episode batch (E episodes per run in parallel, E = `num_envs`):
  reset with each run's next E episode seeds -> 200 slots of (act with Gaussian noise of the
  episode's std, or uniform during warm-up; env.step; store (s, a, r, s', terminated=0); maybe
  update) -> write the E episodes and their /pfdrl/train metrics -> checkpoint if due.

Greedy evaluation (`eval_every` K > 0, `_evaluate`): before the first episode, after every K
training episodes and at the end, each run's current actors act without noise on the standard evaluation worlds
(`rollout.EVAL_SEED`), logged as evaluations (phase "eval") beside a checkpoint of the actors;
it uses its own environments and no generator, so training goes on exactly as without it.

Resume: `run_dir/resume.safetensors` (written atomically at every checkpoint) holds the learner,
its replay buffer and the RNG states, so a resumed run continues exactly as an uninterrupted
one would. The MCAP log's `checkpoint/ep<K>.safetensors` attachments hold the networks and
optimiser state for `evaluate` and for sharing (no replay buffer: it is large).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.errors import DataError, PfdrlError, RunFailure, UsageError
from pfdrl_cli.learn.config import LearnerConfig
from pfdrl_cli.learn.protocol import Learner, Metrics
from pfdrl_cli.rollout import DEFAULT_EVAL_WORLDS
from pfdrl_cli.rundir import LOCK_FILE
from pfdrl_cli.scalars import ScalarWriter, columns, tensorboard_available
from pfdrl_cli.sim import Scenario, UavMecEnv, spawn_env_seeds
from pfdrl_cli.sim import physics as ph
from pfdrl_cli.sim.shield import shield_actions

RESUME_FILE = "resume.safetensors"
EVAL_POINTS = 20  # the default --eval-every gives a run about this many greedy evaluations
EVAL_EVERY_MIN = 5  # ... but evaluates at most every 5 episodes (short runs)


def default_eval_every(episodes: int, num_envs: int = 1) -> int:
    """--eval-every's default: ceil(episodes / 20), at least 5, rounded up to a multiple of
    --envs. With the evaluation before training: 300 episodes: 15, 21 evaluations; 100: 5, 21;
    40: 5, 9; 5 or fewer: at the start and the end only."""
    k = max(EVAL_EVERY_MIN, -(-int(episodes) // EVAL_POINTS))
    return -(-k // num_envs) * num_envs


@dataclass(frozen=True)
class TrainSpec:
    scenario: Scenario
    learner: LearnerConfig
    episodes: int
    seeds: tuple[int, ...]
    run_dirs: tuple[Path, ...]
    num_envs: int = 1
    record: str = "all"
    checkpoint_every: int = 50
    foxglove: bool = False
    command: str = ""
    preset: str = "cpu"
    resume: bool = False
    extra_config: dict[str, Any] = field(default_factory=dict)
    tensorboard: bool | None = None  # TensorBoard event files beside progress.csv; None: when [tb] is installed
    eval_every: int | None = None  # greedy evaluation every K episodes; None: default_eval_every; 0: none
    eval_worlds: int = DEFAULT_EVAL_WORLDS  # W standard evaluation worlds per evaluation

    @property
    def eval_period(self) -> int:
        """K, resolved: 0 when the run does not evaluate."""
        return default_eval_every(self.episodes, self.num_envs) if self.eval_every is None else self.eval_every

    def config_dict(self) -> dict[str, Any]:
        """The full resolved configuration, as logged in `pfdrl.run` and `config.toml`."""
        return {
            "learner": self.learner.to_dict(),
            "train": {"episodes": self.episodes, "num_envs": self.num_envs, "record": self.record,
                      "checkpoint_every": self.checkpoint_every, "preset": self.preset, "foxglove": self.foxglove,
                      "eval_every": self.eval_period, "eval_worlds": self.eval_worlds},
            "scenario": self.scenario.to_dict(),
            **self.extra_config,
        }


@dataclass
class EpisodeEvent:
    """One run's batch of finished episodes."""

    run: int
    run_dir: Path
    episodes_done: int
    episodes_total: int
    summaries: list[dict[str, Any]]
    metrics: dict[str, Any]
    noise_std: float
    wall_s: float
    checkpoint: str | None = None
    evaluation: list[dict[str, Any]] | None = None  # the greedy evaluation after this batch (one summary per world)


@dataclass
class DoneEvent:
    run: int
    run_dir: Path
    status: str  # "finished" | "interrupted"
    episodes_done: int
    last_checkpoint: str | None
    wall_s: float


_LENT: dict[str, RunLock] = {}  # directory (resolved) -> the RunLock this process holds on it with lend=True


class RunLock:
    """An exclusive advisory lock (flock on `.lock`) on a run or compare directory: one owner at a time.

    A second holder, in this process or another, is refused with one line; the kernel drops the
    lock when its process dies, kill -9 included. `lend=True`: this process owns the directory and
    lends it to the code it calls (a command takes the lock before it writes config.toml, then
    `train` joins it). `wait_s`: how long to wait for a holder that is stopping, such as a compare
    worker orphaned by a kill -9 that finishes its episode and checkpoints, before refusing.
    Taking the lock removes the stale temp files of atomic writes killed in the directory.
    """

    def __init__(self, run_dir: Path, *, option: str = "--out", doing: str = "training into it",
                 lend: bool = False, wait_s: float = 0.0) -> None:
        self.path = Path(run_dir) / LOCK_FILE
        self._message = f"{option} {run_dir}: another pfdrl process is {doing}"
        self._lend, self._wait_s = lend, wait_s
        self._key = str(Path(run_dir).resolve())
        self._fd: int | None = None
        self._joined = False

    def __enter__(self) -> RunLock:
        if self._key in _LENT:
            self._joined = True
            return self
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self._wait_s
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    os.close(self._fd)
                    self._fd = None
                    raise UsageError(self._message) from None
                time.sleep(0.1)
        if self._lend:
            _LENT[self._key] = self
        from pfdrl_cli.rundir import remove_stale_temps

        remove_stale_temps(self.path.parent)  # under the lock: no write of ours is in flight here
        return self

    def __exit__(self, *exc: object) -> None:
        if self._joined:
            self._joined = False
            return
        if _LENT.get(self._key) is self:
            del _LENT[self._key]
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class _Run:
    """Per-run state that is not batched: seeds, noise generator, writer, counters."""

    def __init__(self, index: int, seed: int, run_dir: Path) -> None:
        self.index, self.seed, self.run_dir = index, int(seed), run_dir
        ss = np.random.SeedSequence(self.seed)
        self.episode_root, noise_ss = ss.spawn(2)
        self.noise_rng = np.random.default_rng(noise_ss)
        self.episodes_done = 0
        self.last_checkpoint: str | None = None
        self.metric_totals: dict[str, np.ndarray] = {}  # this episode batch's update rounds, summed (or the last)
        self.metric_rounds = 0
        self.scalars: ScalarWriter | None = None  # progress.csv (pfdrl_cli/scalars.py)
        self.progress_rows: int | None = None  # the rows of it the resume file covers

    def progress(self, summary: dict[str, Any], **row: Any) -> None:
        """One row of progress.csv (ScalarWriter.write); the writer is opened with the run's log."""
        assert self.scalars is not None
        self.scalars.write(summary, **row)

    def next_env_seeds(self, count: int) -> np.ndarray:
        return spawn_env_seeds(self.episode_root, count)

    def restore_seed_streams(self, spawned: int, noise_state: dict[str, Any]) -> None:
        root = np.random.SeedSequence(self.seed).spawn(2)[0]
        # the episode stream past the `spawned` episodes already run, without creating their
        # children (the count comes from a file: 10^8 children would take gigabytes)
        self.episode_root = np.random.SeedSequence(root.entropy, spawn_key=root.spawn_key, pool_size=root.pool_size,
                                                   n_children_spawned=spawned)
        self.noise_rng.bit_generator.state = noise_state


def train(spec: TrainSpec, should_stop: Callable[[], bool] = lambda: False) -> Iterator[EpisodeEvent | DoneEvent]:
    """Train R runs; yields an EpisodeEvent per run per episode batch, then a DoneEvent per run."""
    from pfdrl_cli.learn import StackedMaddpg
    from pfdrl_cli.record import EpisodeBuffer, RunWriter, next_segment_path, write_summary

    sc, cfg = spec.scenario, spec.learner
    R, E, N = len(spec.seeds), spec.num_envs, sc.num_uavs
    from pfdrl_cli.limits import check_training

    # a resumed run's scenario and counts come from its files: checked here too, before any array
    check_training(sc, cfg, runs=R, envs=E, episodes=spec.episodes, seeds=spec.seeds)
    if spec.episodes % E:
        raise UsageError(f"--episodes ({spec.episodes}) must be a multiple of --envs ({E})")
    check_eval(spec.eval_period, spec.eval_worlds, E)
    runs = [_Run(i, s, d) for i, (s, d) in enumerate(zip(spec.seeds, spec.run_dirs, strict=True))]
    locks: list[RunLock] = []
    writers = []
    try:
        # every lock first: a busy directory is refused at once, before the replay buffers are
        # allocated and before seconds of reading a resume file that its owner may be replacing;
        # a refusal releases the locks taken
        for r in runs:
            locks.append(RunLock(r.run_dir).__enter__())
        env = UavMecEnv(sc, num_envs=R * E, seed=0)  # episode seeds always come from the runs
        learner: Learner = StackedMaddpg(cfg, env.obs_index, env.state_dim, seeds=list(spec.seeds),
                                         episode_slots=sc.episode_slots)
        env_steps = _resume(learner, runs) if spec.resume else 0
        for r in runs:
            writers.append(RunWriter(
                next_segment_path(r.run_dir), scenario=sc, algo=cfg.algo, seed=r.seed, config=spec.config_dict(),
                command=spec.command, record=spec.record, foxglove=spec.foxglove,
            ).__enter__())
        header = columns({**{k: N if m.per_agent else 0 for k, m in learner.empty_metrics().items()}, "noise_std": 0})
        tensorboard = tensorboard_available() if spec.tensorboard is None else spec.tensorboard
        for r in runs:
            r.scalars = ScalarWriter(r.run_dir, header, resume=spec.resume, resume_rows=r.progress_rows,
                                     resume_episode=r.episodes_done, tensorboard=tensorboard)
        buffers = [EpisodeBuffer(sc, E) for _ in runs]
        t_start = time.perf_counter()
        if spec.eval_period and runs[0].episodes_done == 0:  # the untrained actors: the greedy curve's start
            _evaluate(learner, runs, writers, spec, actors_checkpoint=True, env_steps=env_steps)
        status = "finished"
        while runs[0].episodes_done < spec.episodes:
            if should_stop():
                status = "interrupted"
                break
            t0 = time.perf_counter()
            first = runs[0].episodes_done
            noise_std = cfg.noise_std(first)
            seeds = np.concatenate([r.next_env_seeds(E) for r in runs])
            obs = env.reset(env_seeds=seeds)
            learner.begin_episode(first)
            state = env.state()
            hover = env.hover_reward() if cfg.shaping == "hover" else None  # eq 7 of hovering at s [R*E, N]
            for r, b in zip(runs, buffers, strict=True):
                sl = slice(r.index * E, (r.index + 1) * E)
                b.begin(np.arange(first, first + E), seeds[sl], "train", env.uav_xy[sl], env.user_xy[sl])
            for t in range(sc.episode_slots):
                obs4 = obs.reshape(R, E, N, -1)
                if learner.warming_up(env_steps):
                    action = learner.act(obs4, generator=[r.noise_rng for r in runs], uniform=True, slot=t)
                else:
                    action = learner.act(obs4, noise_std, generator=[r.noise_rng for r in runs], slot=t)
                if not np.isfinite(action).all():
                    raise RunFailure(f"training diverged at episode {first}: non-finite actions; "
                                     f"last good checkpoint: {runs[0].last_checkpoint or 'none'}")
                # The buffer holds the actor's own (noisy) action and the shield counts as part of
                # the environment: the critic is queried at pi(o) in the targets (eq 9) and the
                # actor loss (eq 11), so it must be trained on the same kind of action. Storing the
                # shielded action instead left it extrapolating to actions it never saw (walls,
                # |a| > 1), and its values ran away (docs/learners.md). The log holds what ran.
                actor_action = action
                if cfg.shield == "map":
                    action = shield_actions(env.uav_xy, action.reshape(R * E, N, 2), sc).reshape(action.shape)
                flat_action = action.reshape(R * E, N, 2)
                obs, reward, _, info = env.step(flat_action)
                next_state = env.state()
                # the shaping potential at s' (learner.observe; the log keeps eq 7): env.hover_reward()
                # now, from the step's rates (they are at s'), without a second association
                next_hover = None if hover is None else ph.rate_reward(info["rate_bps"], sc)
                learner.observe(state.reshape(R, E, -1), actor_action, reward.reshape(R, E, N),
                                next_state.reshape(R, E, -1), info["terminated"].reshape(R, E),
                                info["truncated"].reshape(R, E),
                                None if hover is None else hover.reshape(R, E, N),
                                None if next_hover is None else next_hover.reshape(R, E, N), slot=t)
                hover = next_hover
                state = next_state
                env_steps += 1
                m = learner.maybe_update(env_steps)
                if m is not None:
                    _accumulate(runs, m)
                for r, b in zip(runs, buffers, strict=True):
                    sl = slice(r.index * E, (r.index + 1) * E)
                    b.add(action[r.index], reward[sl], {k: v[sl] for k, v in info.items() if _batched(v, R * E)},
                          env.uav_xy[sl], env.user_xy[sl])
            bad = learner.check_finite()
            if bad is not None:
                raise RunFailure(f"training diverged at episode {first + E - 1}: {bad} is not finite; "
                                 f"last good checkpoint: {runs[0].last_checkpoint or 'none'}")
            wall = time.perf_counter() - t0
            batch_summaries, batch_metrics = [], []
            for r, w, b in zip(runs, writers, buffers, strict=True):
                batch_summaries.append(w.write_episodes(b, wall_s=wall))
                rounds = r.metric_rounds
                metrics, sums = _pop_metrics(r, learner)
                batch_metrics.append({**metrics, "rounds": rounds})
                for k in range(E):  # a sum (bytes sent, steps) counts once, with the batch's first episode
                    later = {name: 0.0 for name in sums} if k else {}
                    logged = {**metrics, **later, "noise_std": noise_std}
                    w.write_train(first + k, logged)
                    r.progress(batch_summaries[-1][k], phase="train", env_steps=env_steps, metrics=logged)
                r.episodes_done += E
            ckpt = None
            done_all = runs[0].episodes_done >= spec.episodes
            periodic = spec.checkpoint_every and runs[0].episodes_done % spec.checkpoint_every == 0
            K, evals = spec.eval_period, None
            if K and (runs[0].episodes_done % K == 0 or done_all):  # logged before the resume file moves past it
                evals = _evaluate(learner, runs, writers, spec, actors_checkpoint=not (periodic or done_all),
                                  env_steps=env_steps)
            if periodic or done_all:  # checkpoint_every = 0: at the end only (as --help says)
                ckpt = _checkpoint(learner, runs, writers, env_steps, spec, time.perf_counter() - t_start)
            for r in runs:
                yield EpisodeEvent(r.index, r.run_dir, r.episodes_done, spec.episodes, batch_summaries[r.index],
                                   batch_metrics[r.index], noise_std, wall, ckpt,
                                   None if evals is None else evals[r.index])
        unsaved = runs[0].last_checkpoint != f"ep{runs[0].episodes_done}"
        if status == "interrupted" and runs[0].episodes_done and unsaved:
            _checkpoint(learner, runs, writers, env_steps, spec, time.perf_counter() - t_start)
        total = time.perf_counter() - t_start
        for r in runs:
            write_summary(r.run_dir, _summary(r, spec, status, total))
            yield DoneEvent(r.index, r.run_dir, status, r.episodes_done, r.last_checkpoint, total)
    finally:
        for w in writers:
            w.__exit__(None, None, None)
        for r in runs:
            if r.scalars is not None:
                r.scalars.close()
        for lk in locks:
            lk.__exit__()


def check_eval(eval_every: int | None, eval_worlds: int, num_envs: int) -> None:
    """--eval-every >= 0 and a multiple of --envs (evaluations fall between episode batches);
    --eval-worlds 1 .. EVAL_WORLDS_MAX. `eval_every` None: the default rule's, valid whenever
    --episodes is (which the command checks on its own)."""
    from pfdrl_cli.limits import EPISODES_MAX, check_count
    from pfdrl_cli.record.schema import EVAL_WORLDS_MAX

    check_count(int(eval_worlds), "--eval-worlds", 1, EVAL_WORLDS_MAX)
    if eval_every is None:
        return
    check_count(int(eval_every), "--eval-every", 0, EPISODES_MAX)
    if eval_every % num_envs:
        raise UsageError(f"--eval-every ({eval_every}) must be a multiple of --envs ({num_envs})")


def _evaluate(learner: Learner, runs: list[_Run], writers: list[Any], spec: TrainSpec, *,
              actors_checkpoint: bool, env_steps: int) -> list[list[dict[str, Any]]]:
    """Greedy evaluation of every run's current actors after its `episodes_done` training episodes:
    W = `spec.eval_worlds` episodes of the standard evaluation worlds (`rollout.EVAL_SEED`, episode i
    is world i), without noise, through the shield when the run trains with it, logged in the run's
    log as evaluations (phase "eval"); with `actors_checkpoint`, the actors are attached as
    `checkpoint/ep<K>` (the networks `pfdrl evaluate RUN --checkpoint epK` reproduces this with).
    Each run's progress.csv gets one row, phase "eval" at episode K: the means over the W worlds.

    The same policy and batching as `evaluate` (`learn.greedy_policy`, DEFAULT_EVAL_ENVS worlds at
    a time), so the returns are equal bit for bit. Nothing of training is touched: the rollout has
    its own environments and draws from no generator, and the learner is only read.
    """
    from pfdrl_cli.learn import greedy_policy
    from pfdrl_cli.rollout import DEFAULT_EVAL_ENVS, EVAL_SEED, run_policy_episodes
    from pfdrl_cli.sim.shield import shielded

    sc, W = spec.scenario, spec.eval_worlds
    sd = learner.state_dict()
    K = runs[0].episodes_done
    out = []
    for r, w in zip(runs, writers, strict=True):
        policy = greedy_policy(sd, run=r.index)
        if spec.learner.shield == "map":
            policy = shielded(policy, sc)
        summaries: list[dict[str, Any]] = []
        for ev in run_policy_episodes(sc, policy, episodes=W, num_envs=min(W, DEFAULT_EVAL_ENVS), seed=EVAL_SEED,
                                      writer=w, trained_episodes=K):
            summaries.extend(ev["summaries"])
        out.append(summaries)
        r.progress(_mean_summary(summaries), phase="eval", env_steps=env_steps, episode=K)
    if actors_checkpoint:
        # what greedy_policy reads: the actors (actor.eval.*) and the learner's meta entries
        actors = {k: v for k, v in sd.items() if k.startswith(("actor.eval.", "meta."))}
        for r, w in zip(runs, writers, strict=True):
            w.write_checkpoint(f"ep{K}", _single_run(actors, r, learner),
                               {"episode": str(K), "algo": spec.learner.algo, "seed": str(r.seed), "run": "0",
                                "contents": "actors"})
    return out


def _mean_summary(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """An evaluation's W episode summaries as one: each UAV's return, energy and violations and
    objective 6a averaged over the worlds (a progress.csv row)."""
    def mean(key: str) -> Any:
        return np.mean(np.asarray([s[key] for s in summaries], dtype=np.float64), axis=0).tolist()
    return {"return": mean("return"), "avg_rate_bps": mean("avg_rate_bps"), "energy_j": mean("energy_j"),
            "violations": mean("violations")}


def _batched(v: Any, rows: int) -> bool:
    return isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == rows


def _accumulate(runs: list[_Run], m: Metrics) -> None:
    """Add one update round's metrics to each run's totals for the episode batch."""
    for r in runs:
        for name, metric in m.items():
            value = np.asarray(metric.value[r.index], dtype=np.float64)
            total = r.metric_totals.get(name)
            r.metric_totals[name] = value if total is None or metric.reduce == "last" else total + value
        r.metric_rounds += 1


def _pop_metrics(r: _Run, learner: Learner) -> tuple[dict[str, float | list[float]], set[str]]:
    """Run r's metrics of the episode batch, as /pfdrl/train logs them (name -> a number, or one
    per agent), whatever the learner reports: each as its `reduce` says over the batch's rounds
    (NaN means, zero sums and the current values without a round); and the names that are sums."""
    out: dict[str, float | list[float]] = {}
    sums = set()
    for name, empty in learner.empty_metrics().items():
        total = r.metric_totals.get(name)
        if total is None:
            value = np.asarray(empty.value[r.index], dtype=np.float64)
        else:
            value = total / r.metric_rounds if empty.reduce == "mean" else total
        out[name] = [float(x) for x in value] if empty.per_agent else float(value)
        if empty.reduce == "sum":
            sums.add(name)
    r.metric_totals, r.metric_rounds = {}, 0
    return out, sums


def _checkpoint(learner: Learner, runs: list[_Run], writers: list[Any], env_steps: int, spec: TrainSpec,
                wall_s: float) -> str:
    """Write `checkpoint/ep<K>` into every run's log and refresh each run's resume file."""
    from pfdrl_cli.record import write_summary
    from pfdrl_cli.record.writer import write_safetensors

    # The buffers as views, not a copy (ReplayBuffer.state_dict): serialised run by run below.
    full = {**learner.state_dict(), **learner.buffer.state_dict()}
    name = f"ep{runs[0].episodes_done}"
    for r, w in zip(runs, writers, strict=True):
        nets = {k: v for k, v in full.items() if not k.startswith("buffer.")}
        meta = {"episode": str(r.episodes_done), "env_steps": str(env_steps), "algo": spec.learner.algo,
                "seed": str(r.seed), "run": "0"}
        w.write_checkpoint(name, _single_run(nets, r, learner), meta)
        resume_meta = {
            "episodes_done": str(r.episodes_done), "env_steps": str(env_steps), "checkpoint": name,
            "noise_rng": json.dumps(r.noise_rng.bit_generator.state),
            "episodes_spawned": str(r.episodes_done),
            **({"progress_rows": str(r.scalars.rows)} if r.scalars is not None else {}),
        }
        tensors = _single_run(dict(full), r, learner)
        # streamed from the tensors' memory (views of the buffers): no serialised copy of the file
        arrays = {k: v.detach().contiguous().cpu().numpy() for k, v in tensors.items()}
        write_safetensors(r.run_dir / RESUME_FILE, arrays, resume_meta, "; the previous checkpoint stays usable",
                          checksum=True)
        r.last_checkpoint = name
        write_summary(r.run_dir, _summary(r, spec, "running", wall_s))
    return name


def _single_run(sd: dict[str, Any], r: _Run, learner: Learner) -> dict[str, Any]:
    """Run r's slice of a stacked state dict, shaped as a learner with R = 1 would save it: its
    rows of the entries with a run axis (`learner.per_run`), the shared ones as they are.

    Views, not copies (run r's rows of a [R, ...] tensor are one contiguous block), so that a
    checkpoint of R runs never holds more than one run's serialised bytes beside the buffers.
    """
    if learner.R == 1:
        return sd
    return {k: (v[r.index : r.index + 1] if learner.per_run(k) else v) for k, v in sd.items()}


def _resume(learner: Learner, runs: list[_Run]) -> int:
    """Load every run's resume file into the learner; the env steps they were saved at.

    R > 1 resumes runs that were checkpointed together (one batched task of `pfdrl compare`): the
    per-run entries are stacked along the run axis and everything the runs share (Adam's step,
    the counters, the ring position) must be equal in every file, so the batch continues exactly
    as it would have without the stop (a batched run equals that run alone, bit for bit).
    """
    buffer_keys = {f"buffer.{k}" for k in learner.buffer.FIELDS}
    sds, steps = [], set()
    for r in runs:
        path = r.run_dir / RESUME_FILE
        if not path.is_file():
            raise UsageError(f"--resume {r.run_dir}: no {RESUME_FILE} (the run never reached a checkpoint)")
        # R > 1: the buffers are not read here, but run by run below, as their rows are filled
        sd, meta = _read_resume(path, skip=buffer_keys if len(runs) > 1 else set())
        _check_resume_config(learner, sd, path)
        _check_shapes(learner, sd, path)
        point = _resume_metadata(meta, path)
        _check_log_holds(r.run_dir, point.episodes_done)
        sds.append(sd)
        r.episodes_done, r.last_checkpoint, r.progress_rows = point.episodes_done, point.checkpoint, point.progress_rows
        try:
            r.restore_seed_streams(point.episodes_spawned, point.noise_rng)
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"{path}: resume metadata 'noise_rng' is not a generator state ({_one_line(e)})") from None
        steps.add(point.env_steps)
    try:
        _load_resumed(learner, runs, sds, steps)
    except (KeyError, IndexError, RuntimeError, TypeError, ValueError) as e:  # tensors unlike the learner's
        where = ", ".join(str(r.run_dir / RESUME_FILE) for r in runs)
        raise DataError(f"{where}: does not fit this learner ({type(e).__name__}: {_one_line(e)})") from None
    bad = learner.check_finite()
    if bad is not None:  # what training itself stops on (divergence), never resumed
        raise DataError(f"{runs[0].run_dir / RESUME_FILE}: {bad} holds non-finite values; "
                        f"{_fallback(runs[0].run_dir)}")
    return steps.pop()


def _load_resumed(learner: Learner, runs: list[_Run], sds: list[dict[str, Any]], steps: set[int]) -> None:
    """Load the resume files' tensors into the learner: one file as it is, several stacked."""
    import torch

    if len(sds) == 1:
        learner.load_state_dict(sds[0])
        return
    where = ", ".join(str(r.run_dir) for r in runs)
    if (len(steps) > 1 or len({r.episodes_done for r in runs}) > 1
            or any(set(sd) != set(sds[0]) for sd in sds[1:])):
        raise UsageError(f"runs {where} were not checkpointed together; resume them one by one")
    merged = {}
    for k, v in sds[0].items():
        if learner.per_run(k):
            merged[k] = torch.cat([sd[k] for sd in sds])
        elif all(torch.equal(sd[k], v) for sd in sds[1:]):
            merged[k] = v
        else:
            raise UsageError(f"runs {where} were not checkpointed together ({k} differs); "
                             "resume them one by one")
    merged.pop("buffer.size", None)  # load the nets, Adam and counters; then the buffers, run by run
    merged.pop("buffer.ptr", None)
    learner.load_state_dict(merged)
    # each run's buffer fields read from its file one at a time, as load_runs copies them in: one
    # field of one file in memory beside the buffers, not a whole file and its parsed copy
    learner.buffer.load_runs(_LazyResume(r.run_dir / RESUME_FILE) for r in runs)


def _check_shapes(learner: Learner, sd: dict[str, Any], path: Path) -> None:
    """Each tensor of a resume file has the shape and dtype this learner saves for one run. Loading copies a
    tensor into place through a reshape, so one of another shape but as many elements (a
    transposed weight) would load scrambled instead of failing."""
    own = {k: v for k, v in learner.state_dict().items() if not k.startswith("meta.")}
    buffer = learner.buffer.state_dict()  # views of the (empty) buffer: its fields' dtypes and shapes
    # dtypes first: a float where a count belongs (inf, NaN) would fail int() below untidily
    for k, v in {**own, **buffer}.items():
        if k in sd and sd[k].dtype != v.dtype:
            raise DataError(f"{path}: {k} is {str(sd[k].dtype).removeprefix('torch.')}, this learner's is "
                            f"{str(v.dtype).removeprefix('torch.')}")
    want = {k: tuple(v.shape) for k, v in own.items()}
    want = {k: (1, *s[1:]) if learner.per_run(k) else s for k, s in want.items()}
    if "buffer.size" in sd:  # one run: its buffer fields are [1, size, ...] of the fields' own shapes
        size = sd["buffer.size"]
        if size.ndim != 0 or not 0 <= int(size) <= learner.buffer.capacity:
            raise DataError(f"{path}: buffer.size {size.tolist()} is not a fill level of a buffer of "
                            f"{learner.buffer.capacity} transitions")
        for k, v in buffer.items():
            if v.ndim >= 2:
                want[k] = (1, int(size), *v.shape[2:])
    for k, shape in want.items():
        if k in sd and tuple(sd[k].shape) != shape:
            raise DataError(f"{path}: {k} has shape {list(sd[k].shape)}, this learner's is {list(shape)}")


def _one_line(e: object) -> str:
    """An exception's text as one line (torch's errors span several), at most 300 characters."""
    text = " ".join(str(e).split())
    return text if len(text) <= 300 else text[:297] + "..."


@dataclass(frozen=True)
class _ResumePoint:
    episodes_done: int
    episodes_spawned: int
    env_steps: int
    checkpoint: str
    noise_rng: dict[str, Any]
    progress_rows: int | None = None  # progress.csv rows the checkpoint covers (None: a file that predates it)


_COUNT = re.compile(r"[0-9]{1,19}")
_CHECKPOINT = re.compile(r"ep[0-9]{1,19}")


def _resume_metadata(meta: dict[str, str], path: Path) -> _ResumePoint:
    """A resume file's metadata, type- and range-checked: a file is data, its claims are bounded
    (a claim of 10^8 episodes must not become 10^8 of anything)."""
    from pfdrl_cli.limits import EPISODES_MAX, SEED_MAX

    def count(key: str, most: int) -> int:
        v = meta.get(key)
        if not isinstance(v, str) or not _COUNT.fullmatch(v):
            raise DataError(f"{path}: resume metadata {key!r} is not a count ({v!r})")
        if int(v) > most:
            raise DataError(f"{path}: resume metadata {key!r} claims {v}, more than {most} (pfdrl's limit)")
        return int(v)

    done, spawned = count("episodes_done", EPISODES_MAX), count("episodes_spawned", EPISODES_MAX)
    steps = count("env_steps", SEED_MAX)
    checkpoint = meta.get("checkpoint")
    if not isinstance(checkpoint, str) or not _CHECKPOINT.fullmatch(checkpoint):
        raise DataError(f"{path}: resume metadata 'checkpoint' is not a checkpoint name ({checkpoint!r})")
    try:
        noise = json.loads(meta.get("noise_rng", ""))
    except (ValueError, RecursionError):
        noise = None
    if not isinstance(noise, dict):
        raise DataError(f"{path}: resume metadata 'noise_rng' is not a JSON object")
    rows = count("progress_rows", SEED_MAX) if "progress_rows" in meta else None
    return _ResumePoint(done, spawned, steps, checkpoint, noise, rows)


def _check_log_holds(run_dir: Path, episodes_done: int) -> None:
    """Refuse a resume that would leave a gap in the log: every episode before the resume point
    must be in it. A kill leaves none (a checkpoint is written after its episodes are flushed),
    but a corrupt record in the middle of a segment ends that segment's readable part, and the
    episodes after it, up to the resume point, could never be logged again (re-running them from
    the resume file is not possible: it holds the learner after them)."""
    from pfdrl_cli.record import open_log
    from pfdrl_cli.record.reader import _ranges

    log = open_log(run_dir)
    have = {e["episode"] for e in log.episodes()}
    missing = [k for k in range(episodes_done) if k not in have]
    if missing:
        why = "; ".join(log.problems) or "they are not in any segment"
        raise DataError(f"--resume {run_dir}: its log lacks episodes {_ranges(missing)} of the {episodes_done} its "
                        f"resume file holds ({_one_line(why)}); resuming would leave that gap in the log for good. "
                        "Start the run again in another directory (this one stays as it is)")


def _fallback(run_dir: Path) -> str:
    """Which checkpoint is left when a run's resume file is unusable: the log's last one, which
    carries its own CRC (`evaluate` reads it); training cannot go on from it (no replay buffer)."""
    from pfdrl_cli.evaluation import latest_checkpoint
    from pfdrl_cli.record import open_log

    try:
        names = open_log(run_dir).checkpoint_names()
    except PfdrlError:
        names = []
    last = latest_checkpoint(names) or (names[-1] if names else None)
    if last is None:
        return "the log holds no intact checkpoint either; start the run again"
    return (f"fall back to the log's last checkpoint {last} (CRC-checked): pfdrl evaluate {run_dir} --checkpoint "
            f"{last}; to train on, start the run again (a log checkpoint holds no replay buffer)")


@contextlib.contextmanager
def _open_resume(path: Path) -> Iterator[Any]:
    """safetensors' `safe_open` on a resume file (tensors read one by one from the file, not from a
    copy of it in memory); a file that is not valid safetensors is a one-line DataError."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            yield f
    except (SafetensorError, ValueError, TypeError) as e:
        raise DataError(f"{path}: not a valid safetensors resume file ({_one_line(e)})") from None


def _read_resume(path: Path, skip: set[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """(tensors but those in `skip`, metadata) of a resume file whose checksum matches."""
    meta = _verify_resume(path)
    with _open_resume(path) as f:
        return {k: f.get_tensor(k) for k in f.keys() if k not in skip}, meta


_HEADER_MAX = 100 * 2**20  # safetensors' own limit on a header


def _verify_resume(path: Path) -> dict[str, str]:
    """The metadata of a resume file, once its checksum (writer.CHECKSUM_KEY) matches the file.

    Resume files written by pfdrl < 0.2 carry no checksum: they load unchecked, as they did. A
    mismatch (a flipped bit in a weight, the header or the metadata; a partial copy) is refused
    with the checkpoint to fall back to. Read in 1 MiB blocks: the file is never held in memory.
    """
    import hashlib

    from pfdrl_cli.record.writer import CHECKSUM_KEY

    bad = DataError(f"{path}: not a valid safetensors resume file (bad header)")
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            n = int.from_bytes(f.read(8), "little")
            if size < 8 or not 0 < n <= min(size - 8, _HEADER_MAX):
                raise bad
            header = json.loads(f.read(n))
            meta = header.get("__metadata__", {}) if isinstance(header, dict) else None
            if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
                raise bad
            stored = meta.pop(CHECKSUM_KEY, None)
            if stored is None:
                return meta  # written by pfdrl < 0.2: no checksum, loaded unchecked (safe_open checks the layout)
            ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"]
            if not all(isinstance(e, int) for e in ends) or size - 8 - n != max(ends, default=0):
                raise DataError(f"{path}: not a valid safetensors resume file ({size - 8 - n} bytes of tensors "
                                f"where its header has {max(ends, default=0)}: cut short or extended)")
            if not meta:
                del header["__metadata__"]
            h = hashlib.sha256(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
            while block := f.read(1 << 20):
                h.update(block)
    except (ValueError, UnicodeDecodeError, RecursionError, KeyError, IndexError, TypeError):
        raise bad from None
    if "sha256:" + h.hexdigest() != stored:
        raise DataError(f"{path}: fails its checksum (the file changed after pfdrl wrote it: a flipped bit or a "
                        f"partial copy) and cannot be resumed; {_fallback(path.parent)}")
    return meta


class _LazyResume:
    """A resume file's tensors as `ReplayBuffer.load_runs` reads them (`[key]`, `pop(key, default)`),
    each read from the file when asked and not kept."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __getitem__(self, key: str) -> Any:
        with _open_resume(self.path) as f:
            if key not in f.keys():
                raise KeyError(key)
            return f.get_tensor(key)

    def pop(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default


def _check_resume_config(learner: Learner, sd: dict[str, Any], path: Path) -> None:
    """Refuse to resume a run with a learner configured unlike the one that trained it.

    `train --resume` rebuilds the config from the log, so this guards `compare` re-runs, whose
    config comes from today's defaults plus --learner: a run started under other defaults would
    otherwise go on as a different learner on the same weights.
    """
    try:
        meta = json.loads(bytes(sd["meta.config"].numpy().tobytes()).decode())
        raw = meta["config"]
    except (KeyError, TypeError, ValueError, RuntimeError, RecursionError):
        meta, raw = {}, None
    if not isinstance(raw, dict):
        raise DataError(f"{path}: holds no learner configuration (meta.config is missing or not JSON with a "
                        "'config' object)")
    try:  # as maddpg.checkpoint_config reads it: fields the file predates take what its version did
        stored = LearnerConfig.from_stored(raw).to_dict()
    except UsageError as e:
        raise DataError(f"{path}: its learner configuration is not one this version reads ({e})") from None
    if raw.get("obs_encoding") == "ego" and "shaping" not in raw:
        raise UsageError(f"{path}: trained with the ego encoding before its critics' joint action became "
                         "own-first (written by pfdrl 0.1.0 before commit 02b2bc5); this version cannot resume it")
    current = learner.config.to_dict()
    if learner.config.time_input == "slot":  # its networks read t / T: T must be the one they trained with
        T = meta.get("episode_slots")  # meta holds a 'config' object here, so it is a dict
        if T != learner.episode_slots:
            raise DataError(f"{path}: its time-aware learner measured the slot against episodes of {T!r} slots, "
                            f"this scenario's have {learner.episode_slots}")
    from pfdrl_cli.learn.algos import ALGORITHMS

    # options of other algorithms do nothing here (a maddpg run stored before target_mix existed
    # resumes under today's default of it)
    unread = {o for a in ALGORITHMS.values() for o in a.options} - set(ALGORITHMS[learner.config.algo].options)
    diff = [k for k in current if k != "device" and k not in unread and stored.get(k) != current[k]]
    if diff:
        detail = ", ".join(f"{k} {stored.get(k)!r} there, {current[k]!r} here" for k in diff)
        raise UsageError(f"{path}: trained with another learner configuration ({detail}); resume it with "
                         f"the options it was trained with (e.g. --learner {diff[0]}={stored.get(diff[0])}), "
                         "or start it again in a new directory")


def resume_config(log: Any) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(learner table, train table, the last segment's record mode) of a training log's config, as
    `train --resume` reads them: a log is data, so each is checked to be what `TrainSpec.config_dict`
    writes before it is used."""
    config = log.metadata["config"]
    learner, tr = config.get("learner"), config.get("train")
    if not isinstance(learner, dict) or not isinstance(tr, dict):
        raise DataError(f"{log.path}: its pfdrl.run config has no learner and train tables (not a log of pfdrl train)")
    counts = {"episodes": 1, "num_envs": 1, "checkpoint_every": 0}  # the least each may be
    kinds: dict[str, type] = {"foxglove": bool, "preset": str}
    # greedy evaluation: a log written before it has neither key, and its run resumes without it
    tr = {"eval_every": 0, "eval_worlds": DEFAULT_EVAL_WORLDS, **tr}
    counts |= {"eval_every": 0, "eval_worlds": 1}
    for key in (*counts, *kinds):
        v = tr.get(key)
        if key in counts:
            ok = isinstance(v, int) and not isinstance(v, bool) and v >= counts[key]
        else:
            ok = isinstance(v, kinds[key])
        if not ok:
            raise DataError(f"{log.path}: its pfdrl.run config's train.{key} is {v!r}, not what pfdrl train writes")
    last = log.segment_metadata[-1]["config"].get("train")
    record = last.get("record", "all") if isinstance(last, dict) else None
    if not isinstance(record, str):
        raise DataError(f"{log.path}: its last segment's config has no train.record mode")
    return learner, tr, record


def resume_point(run_dir: Path) -> tuple[int, int] | None:
    """(episodes_done, env_steps) of a run's resume file once its checksum and metadata check out
    (what `train` decides "nothing to train" on must not be a flipped bit or a hostile claim);
    None if unusable, and resuming it then says why in one line."""
    path = run_dir / RESUME_FILE
    try:
        point = _resume_metadata(_verify_resume(path), path)
    except (OSError, DataError):
        return None
    return point.episodes_done, point.env_steps


def _safetensors_metadata(data: bytes) -> dict[str, str]:
    """The `__metadata__` of a safetensors byte string (its JSON header), without loading tensors."""
    n = int.from_bytes(data[:8], "little")
    if n <= 0 or n > len(data) - 8:
        raise ValueError("bad header length")
    header = json.loads(data[8 : 8 + n])
    meta = header.get("__metadata__", {})
    if not isinstance(meta, dict):
        raise ValueError("bad metadata")
    return {str(k): str(v) for k, v in meta.items()}


def _summary(r: _Run, spec: TrainSpec, status: str, wall_s: float) -> dict[str, Any]:
    return {
        "status": status,
        "algo": spec.learner.algo,
        "seed": r.seed,
        "scenario": spec.scenario.name,
        "episodes_done": r.episodes_done,
        "episodes_total": spec.episodes,
        "last_checkpoint": r.last_checkpoint,
        "wall_s": round(wall_s, 3),
        "preset": spec.preset,
    }
