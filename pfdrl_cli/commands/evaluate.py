"""Evaluate a policy on a scenario and record every episode to a run directory (MCAP log).

Baselines: --policy random | hover | nearest. Prints mean return (sum of eq 7 rewards per UAV
per episode), objective 6a (mean uploading rate per UAV per slot, Mbit/s), energy (J per episode,
all UAVs), constraint violations per episode and the per-UAV return. The run directory gets
run.mcap and summary.json. Episode i of seed S always sees the same world, whatever --envs is.
By default a trained RUN and a baseline both play the standard evaluation worlds (episodes
0..W-1 of seed 1000000, `rollout.EVAL_SEED`): the worlds of `train`'s greedy evaluations, so
`pfdrl evaluate RUN --checkpoint epK` reproduces the evaluation logged after K episodes exactly.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import typer
from rich.table import Table

from pfdrl_cli.commands import complete_list, complete_scenario, examples
from pfdrl_cli.commands.common import Reporter, check_range, default_run_dir, print_json, stderr, stdout
from pfdrl_cli.errors import UsageError
from pfdrl_cli.rollout import DEFAULT_EVAL_ENVS, DEFAULT_EVAL_WORLDS, EVAL_SEED

Policy = Literal["random", "hover", "nearest"]
POLICY_NAMES: tuple[str, ...] = Policy.__args__  # type: ignore[attr-defined]
EXAMPLES = examples("pfdrl evaluate runs/smoke-try --against random,nearest",
                    "pfdrl evaluate runs/smoke-try --checkpoint ep10 --episodes 16",
                    "pfdrl evaluate --policy nearest --scenario paper-45 --episodes 16")


def command(
    run: str | None = typer.Argument(
        None,
        help="A trained run directory or .mcap to evaluate (needs pfdrl train).",
        metavar="RUN",
        show_default=False,
    ),
    policy: Policy | None = typer.Option(None, "--policy", help="Baseline policy."),
    scenario: str | None = typer.Option(
        None, "--scenario", help="Preset name or .toml path. [default: paper-30, or paper-45 with --users 45]",
        autocompletion=complete_scenario,
    ),
    users: int | None = typer.Option(
        None, "--users", help="Number of users M (overrides the scenario's num_users)."
    ),
    episodes: int | None = typer.Option(
        None, "--episodes", help="Episodes to evaluate. [default: for a trained RUN its --eval-worlds, else 16]"
    ),
    envs: int | None = typer.Option(
        None, "--envs", help="Episodes stepped in parallel. [default: min(episodes, 16)]"
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Run seed: fixes every episode's world and the random policy; another seed plays "
        "other worlds. [default: 1000000, the standard evaluation worlds, which no training run plays]"
    ),
    checkpoint: str | None = typer.Option(
        None, "--checkpoint", help="Checkpoint of RUN to evaluate, e.g. ep100. [default: the latest]"
    ),
    against: str | None = typer.Option(
        None, "--against", help="With RUN: also evaluate these baselines on the same worlds, e.g. random,nearest.",
        metavar="POLICY[,POLICY...]", autocompletion=complete_list(POLICY_NAMES),
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        metavar="DIR",
        help="Run directory to create. [default: runs/<scenario>[-u<M>]-<policy>-s<seed>-<UTC timestamp>; for a "
        "trained RUN: runs/<scenario>-eval-<algo>-s<seed>-<UTC timestamp>]",
    ),
    record: str = typer.Option(
        "all", "--record", help="Slots to log: all, every:K (every K-th episode) or summary.",
        metavar="all|every:K|summary",
    ),
    foxglove: bool = typer.Option(
        False, "--foxglove", help="Also log /foxglove/scene for Foxglove's 3D panel."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print the results as one JSON document on stdout."),
) -> None:
    opts = RolloutOptions(episodes=episodes, envs=envs, out=out, record=record, foxglove=foxglove)
    if run is not None:
        if policy is not None or scenario is not None or users is not None:
            raise UsageError("give either a trained RUN or --policy (with --scenario/--users), not both")
        result = evaluate_trained(run, checkpoint=checkpoint, against=against, seed=seed, opts=opts)
    else:
        if policy is None:
            raise UsageError("give a trained RUN (directory or .mcap) or --policy random|hover|nearest")
        if checkpoint is not None or against is not None:
            raise UsageError("--checkpoint and --against need a trained RUN")
        result = evaluate_baseline(
            policy,
            scenario=scenario,
            users=users,
            seed=EVAL_SEED if seed is None else seed,
            opts=dataclasses.replace(opts, episodes=DEFAULT_EVAL_WORLDS if episodes is None else episodes),
        )
    render(result, json_out)


@dataclass(frozen=True)
class RolloutOptions:
    """What every evaluation shares: budget, parallelism, where and what to log. Validated once.
    `episodes` None: the default (a trained run's --eval-worlds, resolved once its log is read)."""

    episodes: int | None
    envs: int | None
    out: Path | None
    record: str
    foxglove: bool

    def __post_init__(self) -> None:
        from pfdrl_cli.record import parse_record_mode

        if self.episodes is not None:
            check_range(self.episodes, "--episodes", lo=1)
        if self.envs is not None:
            check_range(self.envs, "--envs", lo=1)
        parse_record_mode(self.record)


def evaluate_trained(
    run: str,
    *,
    checkpoint: str | None,
    against: str | None,
    seed: int | None,
    opts: RolloutOptions,
) -> dict[str, Any]:
    """Greedy evaluation of a trained run's checkpoint (its actor wrapped as a policy_fn)."""
    from pfdrl_cli.evaluation import load_trained_policy

    path = Path(run)
    if not path.exists():
        raise UsageError(f"RUN {path}: no such file or directory")
    baselines = _parse_against(against)
    trained = load_trained_policy(path, checkpoint)
    sc = trained.scenario
    if opts.episodes is None:  # the worlds of the run's own greedy evaluations
        train_table = trained.config.get("train")
        worlds = train_table.get("eval_worlds") if isinstance(train_table, dict) else None
        ok = isinstance(worlds, int) and not isinstance(worlds, bool) and worlds >= 1
        opts = dataclasses.replace(opts, episodes=worlds if ok else DEFAULT_EVAL_WORLDS)
    episodes = opts.episodes
    assert episodes is not None
    eval_seed = EVAL_SEED if seed is None else seed
    check_range(eval_seed, "--seed", lo=0)
    label = f"{sc.name}-eval"
    config = {"command": "evaluate", "run": str(path), "checkpoint": trained.checkpoint, "episodes": episodes,
              "num_envs": opts.envs, "seed": eval_seed, "record": opts.record, "train_config": trained.config}
    cmd = f"pfdrl evaluate {path} --checkpoint {trained.checkpoint} --episodes {episodes} --seed {eval_seed}"
    result = run_evaluation(sc, trained.policy, algo=trained.algo, label=label, seed=eval_seed, opts=opts,
                            config=config, command=cmd)
    result["checkpoint"] = trained.checkpoint
    result["trained_run"] = str(path)
    if baselines:
        from pfdrl_cli.rollout import aggregate, run_policy_episodes
        from pfdrl_cli.sim import POLICIES

        result["against"] = {}
        for name in baselines:  # the same worlds (episode seeds) as the trained policy, not logged
            rng = np.random.default_rng(np.random.SeedSequence([eval_seed, 0x706F6C]))
            base = POLICIES[name]
            summaries: list[dict[str, Any]] = []
            def policy_fn(o: np.ndarray, t: int, b: Any = base, g: np.random.Generator = rng) -> np.ndarray:
                return b(o, sc, g)  # the baselines read positions only

            for event in run_policy_episodes(sc, policy_fn, episodes=episodes,
                                             num_envs=result["num_envs"], seed=eval_seed, writer=None, phase="eval"):
                summaries.extend(event["summaries"])
            result["against"][name] = aggregate(summaries)
    return result


def _parse_against(against: str | None) -> list[str]:
    if against is None:
        return []
    names = [a.strip() for a in against.split(",") if a.strip()]
    for a in names:
        if a not in POLICY_NAMES:
            raise UsageError(f"--against: unknown policy '{a}' (allowed: {', '.join(POLICY_NAMES)})")
    if not names:
        raise UsageError("--against: empty list")
    return names


def resolve_scenario(scenario: str | None, users: int | None) -> Any:
    from pfdrl_cli.sim import load_scenario

    if users is not None:
        check_range(users, "--users", lo=1)
    name = scenario if scenario is not None else ("paper-45" if users == 45 else "paper-30")
    return load_scenario(name, num_users=users)


def evaluate_baseline(
    policy: str,
    *,
    scenario: str | None,
    users: int | None,
    seed: int,
    opts: RolloutOptions,
) -> dict[str, Any]:
    from pfdrl_cli.sim import POLICIES

    if policy not in POLICY_NAMES:
        raise UsageError(f"--policy must be one of {', '.join(POLICY_NAMES)} (got {policy!r})")
    check_range(seed, "--seed", lo=0)
    sc = resolve_scenario(scenario, users)
    label = sc.name if users is None else f"{sc.name}-u{sc.num_users}"
    rng = np.random.default_rng(
        np.random.SeedSequence([seed, 0x706F6C])
    )  # distinct from the env seeds' stream
    base = POLICIES[policy]

    def policy_fn(obs: np.ndarray, t: int) -> np.ndarray:
        return base(obs, sc, rng)  # the baselines read positions only

    config = {
        "command": "evaluate",
        "policy": policy,
        "scenario": scenario or sc.name,
        "users": users,
        "episodes": opts.episodes,
        "num_envs": opts.envs,
        "seed": seed,
        "record": opts.record,
        "foxglove": opts.foxglove,
    }
    cmd = (
        f"pfdrl evaluate --policy {policy} --scenario {scenario or sc.name}"
        + (f" --users {users}" if users is not None else "")
        + f" --episodes {opts.episodes} --seed {seed} --record {opts.record}"
        + (" --foxglove" if opts.foxglove else "")
    )
    result = run_evaluation(sc, policy_fn, algo=policy, label=label, seed=seed, opts=opts, config=config, command=cmd)
    result["policy"] = policy
    return result


def run_evaluation(
    sc: Any,
    policy_fn: Any,
    *,
    algo: str,
    label: str,
    seed: int,
    opts: RolloutOptions,
    config: dict[str, Any],
    command: str,
) -> dict[str, Any]:
    """Roll a policy out into a new run directory; shared by baselines and trained runs."""
    from pfdrl_cli.record import RunWriter, write_summary
    from pfdrl_cli.rollout import aggregate, run_policy_episodes
    from pfdrl_cli.rundir import own_dir

    episodes, envs, out, record, foxglove = opts.episodes, opts.envs, opts.out, opts.record, opts.foxglove

    assert episodes is not None
    num_envs = min(episodes, DEFAULT_EVAL_ENVS) if envs is None else min(envs, episodes)
    from pfdrl_cli.limits import check_rollout

    check_rollout(sc, envs=num_envs, episodes=episodes, seed=seed)  # before the directory and the arrays
    summaries: list[dict[str, Any]] = []
    target = out if out is not None else default_run_dir(label, algo, seed)
    with own_dir(target, kind="run", doing="writing into it") as run_dir:  # nothing written before its lock
        t0 = time.perf_counter()
        with RunWriter(
            run_dir / "run.mcap",
            scenario=sc,
            algo=algo,
            seed=seed,
            config=config,
            command=command,
            record=record,
            foxglove=foxglove,
        ) as writer:
            total_return = 0.0  # the mean return per UAV of the episodes so far, for the progress
            with Reporter("evaluate", f"evaluating {algo} on {label}", episodes, transient=True) as progress:
                for event in run_policy_episodes(
                    sc, policy_fn, episodes=episodes, num_envs=num_envs, seed=seed, writer=writer, phase="eval"
                ):
                    summaries.extend(event["summaries"])
                    total_return += sum(sum(s["return"]) / len(s["return"]) for s in event["summaries"])
                    progress.update(event["done"], f"return {total_return / len(summaries):.2f}")
            log_path = writer.path
        stats = aggregate(summaries)
        result: dict[str, Any] = {
            **stats,
            "algo": algo,
            "scenario": sc.name,
            "num_uavs": sc.num_uavs,
            "num_users": sc.num_users,
            "seed": seed,
            "num_envs": num_envs,
            "record": record,
            "wall_s": time.perf_counter() - t0,
            "run_dir": str(run_dir),
            "log": str(log_path),
        }
        write_summary(run_dir, {**result, "episodes_detail": summaries})
    return result


def render(result: dict[str, Any], json_out: bool) -> None:
    table = Table(
        title=f"{result['algo']} on {result['scenario']} (N={result['num_uavs']}, M={result['num_users']}, "
        f"{result['episodes']} episodes, seed {result['seed']})"
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row(
        "mean return (per UAV, per episode)", f"{result['mean_return']:.3f} ± {result['std_return']:.3f}"
    )
    table.add_row("objective 6a: mean rate per UAV per slot", f"{result['avg_rate_bps'] / 1e6:.3f} Mbit/s")
    table.add_row("energy per episode (all UAVs)", f"{result['energy_j']:.1f} J")
    table.add_row("violations per episode (all UAVs)", f"{result['violations']:.2f}")
    for n, r in enumerate(result["per_uav_return"]):
        table.add_row(f"return of UAV {n}", f"{r:.3f}")
    for name, st in result.get("against", {}).items():
        table.add_row(f"{name}: mean return / 6a", f"{st['mean_return']:.3f} / {st['avg_rate_bps'] / 1e6:.3f} Mbit/s")
    table.add_row("log", result["log"])
    (stderr if json_out else stdout).print(table)
    if json_out:
        print_json(result)
