"""Limits checked before anything large is allocated: counts, seeds and the memory a command implies.

A command's inputs (a scenario's users x slots, `--envs`, the learner's `--buffer-size`,
`--hidden` and `--batch-size`, the number of runs trained together) decide how much memory it
allocates up front: episode buffers, the replay buffer, the stacked networks and the gradient
step's activations. These functions compute that amount from the inputs alone, before the
first large array exists, and refuse it with one `UsageError` line naming the values and the
bound when it exceeds `MEMORY_MAX_BYTES` or the memory this machine has available
(MemAvailable in /proc/meminfo, else the free physical pages from `os.sysconf`). The estimate
is deliberately simple (array sizes times a small factor for temporaries); it is meant to
refuse a world or learner thousands of times too large, not to predict the peak RSS exactly.

No torch or simulator import here: the CLI calls these before building anything.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pfdrl_cli.errors import UsageError

# The bound on the memory one pfdrl process may plan to allocate, whatever the machine has. The
# largest study pfdrl runs (ten paper-45 runs in one batched learner) plans ~1.5 GiB.
MEMORY_MAX_BYTES = 64 * 2**30
# Episodes per run: a run's seed streams, episode numbers and log times are planned for at most
# this many (10^6 episodes of the paper's 200 slots take about a month of CPU time).
EPISODES_MAX = 10**6
# Seeds are stored as int64 (torch, the replay sampler's keys); evaluate adds 10^6 to a trained
# run's seed, so seeds stay well below 2^63.
SEED_MAX = 2**62
# MCAP log times are uint64 nanoseconds: EPISODES_MAX episodes of a scenario must fit in 2^63 ns
# (below 2^64, with room for the wall-clock origin a log's times start from).
LOG_TIME_MAX_NS = 2**63
EPISODE_SPAN_MAX_S = LOG_TIME_MAX_NS / EPISODES_MAX / 1e9  # 9,223 s of simulated time per episode
# Runs in one compare grid (each a run directory) and its worker processes.
CELLS_MAX = 100_000
JOBS_MAX = 1024
# Episodes stepped in parallel (--envs): past a few dozen the batched step gains nothing more.
ENVS_MAX = 1024
# What a pfdrl process holds before it allocates anything of its own (python, numpy, torch).
PROCESS_BYTES = 256 * 2**20


def available_memory_bytes() -> int | None:
    """Memory this machine can give a new allocation now (bytes), or None where it is unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the kernel reports kB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def device_memory_bytes(device: str) -> int | None:
    """Free memory of a CUDA device (bytes), or None for the CPU or where it cannot be read."""
    if not str(device).startswith("cuda"):
        return None
    try:
        import torch

        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    except (ImportError, RuntimeError, ValueError, AssertionError):
        return None


def memory_bound(device: str = "cpu") -> tuple[int, str]:
    """(bytes, what they are): the smaller of MEMORY_MAX_BYTES and the available memory of the
    machine, or of `device` when that is a CUDA GPU."""
    avail = device_memory_bytes(device) if device != "cpu" else available_memory_bytes()
    if avail is not None and avail < MEMORY_MAX_BYTES:
        return avail, f"the memory {device} has free" if device != "cpu" else "the memory this machine has available"
    return MEMORY_MAX_BYTES, "pfdrl's limit for one process"


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


@dataclass(frozen=True)
class Need:
    """One part of a command's planned memory: what it is (with the values that size it), bytes."""

    what: str
    nbytes: int


def check_memory(parts: Sequence[Need], doing: str, device: str = "cpu") -> None:
    """Refuse with one line when the parts add up to more than `memory_bound(device)`."""
    total = sum(p.nbytes for p in parts)
    bound, where = memory_bound(device)
    if total > bound:
        detail = "; ".join(f"{p.what}: {human_bytes(p.nbytes)}" for p in sorted(parts, key=lambda p: -p.nbytes))
        raise UsageError(f"{doing} needs about {human_bytes(total)} of memory, more than {where} "
                         f"({human_bytes(bound)}): {detail}")


# ---------------------------------------------------------------------------------------------
# what the inputs imply


def episode_bytes(scenario: Any, envs: int) -> Need:
    """The `envs` parallel episodes: the episode buffers [T, E, ...] and the simulator's step.

    Per slot and environment the episode buffer holds 64 B per UAV and 24 B per user
    (record/writer.py's EpisodeBuffer), and writing a batch quantises a copy of it; each
    episode's users' random walk is drawn at reset, [T, M] angles, speeds and 2-d steps in
    float64 (sim/env.py); a step's [E, N, M] float64 temporaries (distances, gains, rates,
    association) are counted 16 times.
    """
    T, N, M = int(scenario.episode_slots), int(scenario.num_uavs), int(scenario.num_users)
    buffers = 2 * T * envs * (64 * N + 24 * M)
    walks = 5 * 8 * T * envs * M
    step = 16 * 8 * envs * N * M
    return Need(f"{envs} environment(s) x {T} slots x (N={N} UAVs, M={M} users)", buffers + walks + step)


def _mlp_params(sizes: Sequence[int]) -> int:
    return sum(i * o + o for i, o in zip(sizes[:-1], sizes[1:], strict=True))


def learner_bytes(scenario: Any, learner: Any, runs: int) -> list[Need]:
    """The learner of `runs` runs: replay buffer, stacked networks, one gradient step's activations.

    Replay: float32 state, next state, action, reward, terminated, steps and slot per transition,
    plus the ego encoding's two user orders (N x M each, 1 to 4 bytes). Networks: actor and critic,
    each with target copy, gradient, two Adam moments and a checkpoint's copy (x6). A gradient
    step keeps about 12 activations of batch x width per layer and network (forward and
    backward of actors, critics and targets).
    """
    N, M = int(scenario.num_uavs), int(scenario.num_users)
    S = 2 * N + 2 * M  # the global state (and o_n) of eq 6's positions
    hidden = tuple(int(h) for h in learner.hidden)
    G = runs * N  # stacked networks
    order_item = 1 if M <= 256 else 2 if M <= 2**15 else 4
    per_transition = 4 * (2 * S + 3 * N + 3) + (2 * N * M * order_item if learner.obs_encoding == "ego" else 0)
    replay = Need(f"replay buffer {runs} run(s) x buffer_size {learner.buffer_size} x {per_transition} B",
                  runs * int(learner.buffer_size) * per_transition)
    extra = 1 if learner.time_input == "slot" else 0  # t / T: one input more
    params = _mlp_params((S + extra, *hidden, 2)) + _mlp_params((S + extra + 2 * N, *hidden, 1))
    nets = Need(f"networks hidden={','.join(map(str, hidden))} x {G} agents", 6 * 4 * G * params)
    widths = (S + extra + 2 * N, *hidden, 2)
    acts = Need(f"gradient step batch_size {learner.batch_size} x hidden x {G} agents",
                12 * 4 * G * int(learner.batch_size) * sum(widths))
    return [replay, nets, acts]


# ---------------------------------------------------------------------------------------------
# the checks the commands call


def check_count(value: int, option: str, lo: int, hi: int) -> None:
    """An integer option in [lo, hi], one line otherwise (no overflow further down)."""
    if not lo <= value <= hi:
        raise UsageError(f"{option} must be in [{lo}, {hi}] (got {value})")


def check_seeds(seeds: Iterable[int], option: str = "--seed") -> None:
    for s in seeds:
        check_count(int(s), option, 0, SEED_MAX)


def check_episodes(episodes: int, scenario: Any, option: str = "--episodes") -> None:
    """Episodes per run: at most EPISODES_MAX, and their log times within LOG_TIME_MAX_NS."""
    check_count(int(episodes), option, 1, EPISODES_MAX)
    span_ns = scenario.slot_s * scenario.episode_slots * 1e9
    if episodes * span_ns > LOG_TIME_MAX_NS:
        raise UsageError(f"{option} {episodes}: {episodes} episodes of {span_ns / 1e9:g} s of simulated time "
                         f"overflow the log's nanosecond times (at most {LOG_TIME_MAX_NS} ns)")


def check_training(scenario: Any, learner: Any, *, runs: int, envs: int, episodes: int,
                   seeds: Sequence[int], processes: int = 1, doing: str = "training") -> None:
    """Seeds, episodes and the memory of `processes` trainings of `runs` runs x `envs` envs each."""
    check_seeds(seeds)
    check_episodes(episodes, scenario)
    check_count(envs, "--envs", 1, ENVS_MAX)
    host = [Need("pfdrl and torch", PROCESS_BYTES), episode_bytes(scenario, runs * envs)]
    learner_parts = learner_bytes(scenario, learner, runs)
    device = str(getattr(learner, "device", "cpu"))
    if device.startswith("cuda"):  # the learner's tensors live on the GPU: sized against its memory
        check_memory(learner_parts, doing, device)
    else:
        host += learner_parts
    if processes > 1:
        host = [Need(f"{processes} processes x ({p.what})", processes * p.nbytes) for p in host]
    check_memory(host, doing)


def check_rollout(scenario: Any, *, envs: int, episodes: int, seed: int) -> None:
    """An evaluation of `episodes` episodes, `envs` at a time."""
    check_seeds([seed])
    check_episodes(episodes, scenario)
    check_count(envs, "--envs", 1, ENVS_MAX)
    check_memory([Need("pfdrl and torch", PROCESS_BYTES), episode_bytes(scenario, envs)], "evaluate")


def check_compare(cells: Sequence[Any], learner: Mapping[str, Any] | Iterable[tuple[str, Any]], *,
                  envs: int, jobs: int, batch: bool) -> None:
    """A compare grid: each task (a group of cells trained as one learner, or one cell) checked
    as `check_training`, and the `jobs` largest tasks together, as they run at once."""
    from pfdrl_cli.learn.config import LearnerConfig
    from pfdrl_cli.sim import load_scenario

    check_count(len(cells), "the compare grid's runs (scenarios x algorithms x alphas x periods x seeds)", 1, CELLS_MAX)
    check_count(jobs, "--jobs", 1, JOBS_MAX)
    overrides = dict(learner)
    groups: dict[Any, list[Any]] = {}
    for c in cells:
        groups.setdefault(c.group_key() if batch else (c,), []).append(c)
    sizes: list[tuple[int, list[Need]]] = []
    for group in groups.values():
        c = group[0]
        sc = load_scenario(c.scenario, num_users=c.users, heterogeneity=c.heterogeneity)
        cfg = LearnerConfig.from_preset(c.preset, **{**overrides, "algo": c.algo, "alpha": c.alpha})
        check_training(sc, cfg, runs=len(group), envs=envs, episodes=c.episodes, seeds=[g.seed for g in group],
                       doing=f"compare's task {c.label} on {c.scenario_label}")
        parts = [Need("pfdrl and torch", PROCESS_BYTES), episode_bytes(sc, len(group) * envs)]
        if not cfg.device.startswith("cuda"):  # on a GPU the learner is not in the host's memory
            parts += learner_bytes(sc, cfg, len(group))
        sizes.append((sum(p.nbytes for p in parts), parts))
    sizes.sort(key=lambda s: -s[0])
    at_once = sizes[: max(1, jobs)]
    if len(at_once) > 1:
        total = sum(s for s, _ in at_once)
        check_memory([Need(f"--jobs {jobs}: the {len(at_once)} largest tasks at once", total)], "compare")


__all__ = [
    "CELLS_MAX", "ENVS_MAX", "EPISODES_MAX", "JOBS_MAX", "MEMORY_MAX_BYTES", "SEED_MAX", "available_memory_bytes",
    "check_compare", "check_count", "check_episodes", "check_memory", "check_rollout", "check_seeds",
    "check_training", "device_memory_bytes", "memory_bound"
]
