"""Train MADDPG / F-MADDPG / PF-MADDPG / APF-MADDPG on a scenario and record every episode.

The run directory (--out, default runs/<scenario>-<algo>-s<seed>-<UTC time>) gets run.mcap (every
episode, /pfdrl/train metrics, checkpoints), summary.json, config.toml and resume.safetensors.
Ctrl-C or SIGTERM finishes the episode in flight, writes a checkpoint and prints how to resume.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Any

import typer

from pfdrl_cli.commands.common import print_json, stderr, stdout
from pfdrl_cli.errors import UsageError

ALGOS = ("maddpg", "f-maddpg", "pf-maddpg", "apf-maddpg")
PRESETS = ("cpu", "paper", "smoke")
DEFAULT_EPISODES = 300


def default_run_dir(scenario: str, algo: str, seed: int) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return Path("runs") / f"{scenario}-{algo}-s{seed}-{stamp}"


def prepare_out_dir(out: Path, resume: bool, option: str = "--out") -> Path:
    """Refuse a file, or a directory that already holds a run (unless resuming); create it."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{option} {out}: is a file, expected a run directory")
    holds_run = out.is_dir() and any(out.glob("run*.mcap"))
    if holds_run and not resume:
        raise UsageError(f"{option} {out}: already holds a run (use --resume {out} to continue it, or another --out)")
    if resume and not holds_run:
        raise UsageError(f"--resume {out}: no run here (no run.mcap)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def resolve_scenario(scenario: str | None, users: int | None, uavs: int | None, heterogeneity: float | None = None):
    from pfdrl_cli.sim import load_scenario

    name = scenario or (f"paper-{users}" if users in (30, 45) else "paper-30")
    overrides: dict[str, Any] = {"num_users": users, "num_uavs": uavs, "heterogeneity": heterogeneity}
    return load_scenario(name, **overrides)


def command(
    users: int = typer.Option(None, "--users", help="Number of ground users M (30 or 45 pick the paper presets)."),
    uavs: int = typer.Option(None, "--uavs", help="Number of UAVs N (default: the scenario's, 4)."),
    scenario: str = typer.Option(None, "--scenario", help="Scenario preset name or .toml path (default paper-30/-45)."),
    algo: str = typer.Option("pf-maddpg", "--algo", help="maddpg | f-maddpg | pf-maddpg | apf-maddpg."),
    alpha: float = typer.Option(None, "--alpha", help="Mixing weight alpha in [0, 1] (eqs 17-18; default 0.7)."),
    personalize: str = typer.Option(None, "--personalize", help="Where theta* goes: target (Algorithm 1) | eval."),
    aggregate_every: int = typer.Option(None, "--aggregate-every", help="Update rounds between aggregations."),
    rho: str = typer.Option(None, "--rho", help="Aggregation weights rho_n: uniform | buffer."),
    episodes: int = typer.Option(None, "--episodes", help="Training episodes of episode_slots (200) slots each "
                                 f"[default: {DEFAULT_EPISODES}; with --resume: the run's own total]."),
    envs: int = typer.Option(1, "--envs", help="Episodes simulated in parallel (each logged as its own episode)."),
    seed: int = typer.Option(0, "--seed", help="Seed of everything (networks, episodes, noise)."),
    preset: str = typer.Option("cpu", "--preset", help="Update cadence: cpu (default) | paper (Algorithm 1) | smoke."),
    device: str = typer.Option("cpu", "--device", help="Torch device: cpu | cuda."),
    out: Path = typer.Option(None, "--out", help="Run directory (created; refused if it holds another run)."),
    record: str = typer.Option("all", "--record", help="Which episodes' slots to log: all | every:K | summary."),
    checkpoint_every: int = typer.Option(50, "--checkpoint-every", help="Episodes between checkpoints (0: end only)."),
    resume: Path = typer.Option(None, "--resume", help="Continue the run in this directory from its last checkpoint."),
    foxglove: bool = typer.Option(False, "--foxglove", help="Also log /foxglove/scene for Foxglove's 3D panel."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    from pfdrl_cli.commands.common import check_range

    if episodes is not None:
        check_range(episodes, "--episodes", 1)
    check_range(envs, "--envs", 1, 1024)
    check_range(checkpoint_every, "--checkpoint-every", 0)
    if users is not None:
        check_range(users, "--users", 1)
    if uavs is not None:
        check_range(uavs, "--uavs", 1)
    if alpha is not None:
        check_range(alpha, "--alpha", 0.0, 1.0)
    if algo not in ALGOS:
        raise UsageError(f"--algo: unknown algorithm '{algo}' (allowed: {', '.join(ALGOS)})")
    if preset not in PRESETS:
        raise UsageError(f"--preset: unknown preset '{preset}' (allowed: {', '.join(PRESETS)})")
    _check_record(record)
    _check_device(device)
    if episodes is not None and episodes % envs:
        raise UsageError(f"--episodes ({episodes}) must be a multiple of --envs ({envs})")

    if resume is not None:
        spec = _resume_spec(resume, episodes, record, device)
    else:
        sc = resolve_scenario(scenario, users, uavs)
        from pfdrl_cli.learn import LearnerConfig

        try:
            cfg = LearnerConfig.from_preset(preset, algo=algo, alpha=alpha, personalize=personalize,
                                            aggregate_every=aggregate_every, rho=rho, device=device)
        except UsageError as e:
            raise UsageError(str(e).replace("learner option ", "--").replace("_", "-")) from None
        run_dir = prepare_out_dir(out or default_run_dir(sc.name, algo, seed), resume=False)
        from pfdrl_cli.training import TrainSpec

        spec = TrainSpec(scenario=sc, learner=cfg, episodes=episodes or DEFAULT_EPISODES, seeds=(seed,),
                         run_dirs=(run_dir,),
                         num_envs=envs, record=record, checkpoint_every=checkpoint_every, foxglove=foxglove,
                         command=" ".join(["pfdrl", *sys.argv[1:]]), preset=preset)
    result = run_with_progress(spec, json_out)
    if json_out:
        print_json(result)
    else:
        _render(result)


def _check_record(record: str) -> None:
    if record in ("all", "summary"):
        return
    if record.startswith("every:"):
        k = record.split(":", 1)[1]
        if k.isdigit() and int(k) >= 1:
            return
    raise UsageError(f"--record: '{record}' is not all, summary or every:K with K >= 1")


def _check_device(device: str) -> None:
    if device == "cpu":
        return
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"--device {device}: no CUDA GPU is available here (use --device cpu)")
        return
    raise UsageError(f"--device: '{device}' is not cpu or cuda[:K]")


def _resume_spec(run_dir: Path, episodes: int | None, record: str, device: str):
    from pfdrl_cli.learn import LearnerConfig
    from pfdrl_cli.record import open_log
    from pfdrl_cli.training import TrainSpec

    prepare_out_dir(run_dir, resume=True, option="--resume")
    log = open_log(run_dir)
    meta = log.metadata
    config = meta["config"]
    learner = LearnerConfig.from_dict({**config["learner"], "device": device})
    train_cfg = config["train"]
    total = int(train_cfg["episodes"]) if episodes is None else episodes
    return TrainSpec(scenario=log.scenario, learner=learner, episodes=total, seeds=(int(meta["seed"]),),
                     run_dirs=(run_dir,), num_envs=int(train_cfg["num_envs"]), record=record,
                     checkpoint_every=int(train_cfg["checkpoint_every"]), foxglove=bool(train_cfg["foxglove"]),
                     command=" ".join(["pfdrl", *sys.argv[1:]]), preset=str(train_cfg["preset"]), resume=True)


def run_with_progress(spec: Any, quiet: bool) -> dict[str, Any]:
    """Drive `training.train` with rich progress on stderr and signal-safe stopping."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from pfdrl_cli.training import DoneEvent, EpisodeEvent, train

    stop = {"flag": False}

    def _handler(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    history: list[dict[str, Any]] = []
    done: DoneEvent | None = None
    try:
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TextColumn("{task.fields[stats]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                      console=stderr, transient=False, disable=not stderr.is_terminal) as progress:
            task = progress.add_task(f"{spec.learner.algo} on {spec.scenario.name}", total=spec.episodes, stats="")
            for ev in train(spec, should_stop=lambda: stop["flag"]):
                if isinstance(ev, EpisodeEvent):
                    history.extend(ev.summaries)
                    last = ev.summaries[-1]
                    stats = (f"return {sum(last['return']) / len(last['return']):7.2f}  "
                             f"{last['avg_rate_bps'] / 1e6:5.2f} Mbit/s  energy {sum(last['energy_j']):8.0f} J  "
                             f"viol {sum(last['violations']):3d}  alpha {_fmt_alpha(ev.metrics['alpha'])}")
                    progress.update(task, completed=ev.episodes_done, stats=stats)
                elif isinstance(ev, DoneEvent):
                    done = ev
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert done is not None
    tail = history[-max(1, len(history) // 10):] if history else []
    res: dict[str, Any] = {
        "run_dir": str(done.run_dir),
        "log": str(done.run_dir / "run.mcap"),
        "status": done.status,
        "episodes": done.episodes_done,
        "last_checkpoint": done.last_checkpoint,
        "wall_s": round(done.wall_s, 2),
        "final_mean_return": (sum(sum(h["return"]) / len(h["return"]) for h in tail) / len(tail)) if tail else None,
        "final_avg_rate_bps": (sum(h["avg_rate_bps"] for h in tail) / len(tail)) if tail else None,
    }
    if done.status == "interrupted":
        res["resume_command"] = f"pfdrl train --resume {done.run_dir}"
    return res


def _fmt_alpha(alpha: list[float]) -> str:
    return "[" + " ".join(f"{a:.2f}" for a in alpha) + "]"


def _render(res: dict[str, Any]) -> None:
    stdout.print(f"[bold]{res['status']}[/]: {res['episodes']} episodes in {res['wall_s']:.1f} s -> {res['run_dir']}")
    if res["final_mean_return"] is not None:
        stdout.print(f"last 10% of episodes: mean return {res['final_mean_return']:.2f}, "
                     f"objective 6a {res['final_avg_rate_bps'] / 1e6:.3f} Mbit/s")
    stdout.print(f"checkpoint: {res['last_checkpoint']}  evaluate: pfdrl evaluate {res['run_dir']}")
    if res["status"] == "interrupted":
        stdout.print(f"interrupted; resume with: {res['resume_command']}")
