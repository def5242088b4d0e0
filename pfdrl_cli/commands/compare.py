"""Compare MADDPG, F-MADDPG and PF-MADDPG over seeds and scenarios: Table 1, Figs 2-3 (Fig. 4: --alphas).

Each cell (scenario x algorithm [x alpha] [x aggregation period] x seed) is an ordinary run
directory under --out (<out>/<scenario label>/<algo>[-a<alpha>][-agg<P>]/s<seed>), so every run
can be replayed and evaluated; each also writes
a compact results.json from which the report is rebuilt without the logs (--from DIR...), and
its progress.csv as it trains; with TensorBoard installed (the [tb] extra) each cell's event
files too, so tensorboard --logdir <out> shows every cell's curves side by side.
Re-running the same command skips finished runs and resumes interrupted ones; with the local
backend, Ctrl-C or SIGTERM checkpoints every run in flight and exits 130. The report
(report.md, report.json, curves.csv, PNG figures) goes to --out; exit code 1 if any run failed.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import typer

from pfdrl_cli.commands import complete_list, complete_scenario, examples
from pfdrl_cli.commands.common import (
    check_range,
    invocation,
    parse_float_list,
    parse_int_list,
    print_json,
    stderr,
    stdout,
)
from pfdrl_cli.commands.train import Preset, learner_choice
from pfdrl_cli.errors import Interrupted, RunFailure, UsageError
from pfdrl_cli.learn.algos import ALGOS  # the registry (no torch)

if TYPE_CHECKING:
    Personalize = str
else:
    Personalize = learner_choice("personalize")[0]  # pfdrl < 0.2's names (target, eval) are read too

DEFAULT_EPISODES = 300
EXAMPLES = examples("pfdrl compare --scenario smoke --preset smoke --seeds 2 --episodes 20 --out runs/cmp-smoke",
                    "pfdrl compare --users 45 --algos pf-maddpg --alphas 0.3,0.5,0.7,0.9",
                    "pfdrl compare --scenario moving-45 --algos maddpg,f-maddpg,pf-maddpg --aggregate-every 1,4,16",
                    "pfdrl compare --backend ray --address auto --out /shared/runs/cmp",
                    "pfdrl compare --from runs/cmp-smoke --out runs/cmp-report")


def command(
    users: str = typer.Option(None, "--users", help="Comma-separated user counts M [default: 30,45, the paper "
                              "presets; with --scenario: its own].", metavar="M[,M...]"),
    algos: str = typer.Option("maddpg,f-maddpg,pf-maddpg", "--algos", help="Comma-separated algorithms: "
                              + ", ".join(ALGOS) + ".", metavar="ALGO[,ALGO...]",
                              autocompletion=complete_list(tuple(ALGOS))),
    seeds: int = typer.Option(10, "--seeds", help="Seeds 0..K-1 per cell (the paper's count)."),
    seed_list: str = typer.Option(None, "--seed-list", help="Explicit comma-separated seeds (overrides --seeds).",
                                  metavar="SEED[,SEED...]"),
    episodes: int = typer.Option(DEFAULT_EPISODES, "--episodes", help="Training episodes per run."),
    preset: Preset = typer.Option("cpu", "--preset", help="Learner defaults, as pfdrl train --preset: cpu | paper "
                                  "(Algorithm 1 as written) | paper-cadence | smoke."),
    alphas: str = typer.Option(None, "--alphas", help="PF-MADDPG mixing weights to sweep, e.g. 0.3,0.5,0.7,0.9.",
                               metavar="ALPHA[,ALPHA...]"),
    aggregate_every: str = typer.Option(None, "--aggregate-every", help="Aggregation periods to sweep for the "
                                        "federated algorithms (update rounds per federated round), e.g. 1,4,16,64; "
                                        "the report sets return against federated bytes.", metavar="P[,P...]"),
    heterogeneity: str = typer.Option(None, "--heterogeneity", help="Heterogeneity levels in [0, 1] to sweep.",
                                      metavar="H[,H...]"),
    scenario: str = typer.Option(None, "--scenario", help="Scenario preset or .toml (default paper-30 / paper-45).",
                                 autocompletion=complete_scenario),
    personalize: Personalize | None = typer.Option(None, "--personalize", help="PF-MADDPG reading: target-update "
                                                   "(Algorithm 1) or replace-local.",
                                                   metavar=learner_choice("personalize")[1]),
    learner: list[str] = typer.Option(None, "--learner", help="A learner option for every run, KEY=VALUE with "
                                      "pfdrl train's names (gamma=0.99, obs_encoding=ego, hidden=128,128). "
                                      "Repeatable.", metavar="KEY=VALUE"),
    device: str = typer.Option("cpu", "--device", help="Torch device of the learners.", metavar="cpu|cuda[:K]"),
    out: Path = typer.Option(None, "--out", help="Output directory for runs and report [default: runs/compare-<UTC>].",
                             metavar="DIR"),
    jobs: int = typer.Option(None, "--jobs", help="Tasks at once, each with its share of the CPUs as torch "
                             "threads: worker processes, or Ray tasks [default: the CPU cores; on an existing Ray "
                             "cluster: one per CPU of it]."),
    backend: Literal["local", "ray"] = typer.Option("local", "--backend", help="local: a process pool; ray: Ray "
                                                    "tasks (the [ray] extra)."),
    address: str = typer.Option(None, "--address", envvar="RAY_ADDRESS", metavar="auto|HOST:PORT",
                                help="The Ray cluster to join (docs/compare.md) [default: a private local Ray "
                                "instance]."),
    batch_runs: Literal["auto", "off"] = typer.Option("auto", "--batch-runs", help="auto: train a cell's seeds as "
                                                      "one batched learner; off: one run per task."),
    envs: int = typer.Option(1, "--envs", help="Episodes simulated in parallel within each run."),
    record: str = typer.Option("all", "--record", help="Slots to log per run.", metavar="all|every:K|summary"),
    checkpoint_every: int = typer.Option(50, "--checkpoint-every", help="Episodes between checkpoints."),
    from_dirs: list[Path] = typer.Option(None, "--from", help="Build the report from existing runs/results "
                                         "(directories or results.json files); no training. Repeatable.",
                                         metavar="DIR|FILE"),
    convergence: Literal["relative", "threshold"] = typer.Option("relative", "--convergence", help="T_conv: "
                                                                 "relative (settled within 10% of the learning "
                                                                 "range after the warm-up) or threshold (time to a "
                                                                 "common target)."),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Draw PNG figures (needs [plot])."),
    json_out: bool = typer.Option(False, "--json", help="Print report.json on stdout."),
) -> None:
    from pfdrl_cli.analysis.grid import expand_grid, find_results, read_results
    from pfdrl_cli.analysis.report import build_report, write_figures, write_report

    command_line = invocation()
    t0 = time.perf_counter()
    failed: list[dict[str, Any]] = []
    results: list[Any] = []
    cells: list[Any] = []
    if from_dirs:
        out_dir = out or (from_dirs[0] if from_dirs[0].is_dir() else from_dirs[0].parent)
        files = find_results(list(from_dirs))
        if not files:
            raise UsageError(f"--from: no results.json under {', '.join(map(str, from_dirs))}")
        results = [read_results(f) for f in files]  # read before anything is written
    else:
        algo_list = [a.strip() for a in algos.split(",") if a.strip()]
        for a in algo_list:
            if a not in ALGOS:
                raise UsageError(f"--algos: unknown algorithm '{a}' (allowed: {', '.join(ALGOS)})")
        if not algo_list:
            raise UsageError("--algos: empty list")
        user_list = parse_int_list(users, "--users") if users else (None if scenario else [30, 45])
        seed_values = parse_int_list(seed_list, "--seed-list", minimum=0) if seed_list else None
        if seed_values is None:
            from pfdrl_cli.limits import CELLS_MAX, check_count

            check_count(seeds, "--seeds", 1, CELLS_MAX)
            seed_values = list(range(seeds))
        check_range(episodes, "--episodes", 1)
        check_range(envs, "--envs", 1)
        check_range(checkpoint_every, "--checkpoint-every", 0)
        if episodes % envs:
            raise UsageError(f"--episodes ({episodes}) must be a multiple of --envs ({envs})")
        if jobs is not None:
            check_range(jobs, "--jobs", 1)
        jobs_at_once = jobs or os.cpu_count() or 1  # (an existing Ray cluster's default: its CPUs)
        alpha_list = parse_float_list(alphas, "--alphas", 0.0, 1.0) if alphas else None
        het_list: list[float | None] = (list(parse_float_list(heterogeneity, "--heterogeneity", 0.0, 1.0))
                                        if heterogeneity else [None])
        period_list = (list(dict.fromkeys(parse_int_list(aggregate_every, "--aggregate-every", minimum=1)))
                       if aggregate_every else None)
        from pfdrl_cli.commands.train import _check_record

        _check_record(record)
        overrides = _learner_overrides(learner or [], device, preset)
        if period_list:
            from pfdrl_cli.learn.algos import algorithm

            if any(k == "aggregate_every" for k, _ in overrides):
                raise UsageError("--aggregate-every and --learner aggregate_every=... both set the aggregation "
                                 "period; give one")
            if alpha_list:
                raise UsageError("--aggregate-every and --alphas sweep one axis at a time; give one (a second "
                                 "compare into another --out sweeps the other)")
            if not any(algorithm(a).federated for a in algo_list):
                raise UsageError(f"--aggregate-every: none of --algos ({', '.join(algo_list)}) aggregates")
        scenarios = _scenarios(scenario, user_list, het_list)
        out_dir = out or Path("runs") / time.strftime("compare-%Y%m%dT%H%M%SZ", time.gmtime())
        cells = expand_grid(scenarios=scenarios, algos=algo_list, seeds=seed_values, alphas=alpha_list,
                            episodes=episodes, preset=preset, aggregate_every=period_list)
        for c in cells:
            c.run_dir(out_dir)  # every cell's directory stays under --out, checked before anything is written
        from pfdrl_cli.limits import check_compare

        check_compare(cells, overrides, envs=envs, jobs=jobs_at_once, batch=batch_runs == "auto")  # before any array
    from pfdrl_cli.rundir import own_dir

    # One compare per --out: its lock is held from before the first write (compare-options.json)
    # to the last (the report); --from's default --out is the results directory the user named.
    with own_dir(out_dir, kind="compare", doing="running a compare into it", known=bool(from_dirs) and out is None):
        if not from_dirs:
            from pfdrl_cli.learn.config import PRESETS as LEARNER_PRESETS

            new_options = _check_same_options(out_dir, {"learner": {k: v for k, v in overrides if k != "device"},
                                                        "personalize": personalize, "preset": preset,
                                                        "preset_values": LEARNER_PRESETS[preset]})
            failed, stopped = _run_grid(cells, out_dir, jobs=jobs, backend=backend, address=address,
                                        batch=batch_runs == "auto", command=command_line, envs=envs, record=record,
                                        checkpoint_every=checkpoint_every, personalize=personalize,
                                        learner=overrides, quiet=json_out, new_options=new_options)
            from pfdrl_cli.analysis.runner import cell_state

            # a results file of fewer episodes (a cell trained on to a larger --episodes) is not done
            done = [c for c in cells if cell_state(c, out_dir) == "done"]
            if stopped:
                finished = len(done)
                also = f"; {len(failed)} run(s) failed, e.g. {failed[0]['error']}" if failed else ""
                raise Interrupted(f"interrupted: {finished} of {len(cells)} runs finished, the others stopped at "
                                  f"their last checkpoint; re-run the same command to resume{also}")
            files = [c.run_dir(out_dir) / "results.json" for c in done]
            if not files:
                raise RunFailure(f"every run failed; first error: {failed[0]['error'] if failed else 'unknown'}")
            results = [read_results(f) for f in files]
        report = build_report(results, convergence=convergence)
        wall = time.perf_counter() - t0
        write_report(report, results, out_dir, command=command_line, wall_s=wall)
        figs = write_figures(report, out_dir) if figures else []
        if figures and not from_dirs:
            figs += _trajectory_figure(report, out_dir)
        if json_out:
            import json

            print_json(json.loads((out_dir / "report.json").read_text()))
        else:
            _render(report, out_dir, figs, failed)
    if failed:
        raise RunFailure(f"{len(failed)} run(s) failed, e.g. {failed[0]['cell']['algo']} seed "
                         f"{failed[0]['cell']['seed']}: {failed[0]['error']}")


OPTIONS_FILE = "compare-options.json"
_GRID_KEYS = ("algo", "alpha", "personalize")  # set per cell or by their own flags


def _learner_overrides(items: list[str], device: str, preset: str) -> tuple[tuple[str, Any], ...]:
    """--learner KEY=VALUE items (and --device) -> validated LearnerConfig overrides, sorted by key."""
    import dataclasses

    from pfdrl_cli.commands.train import _check_device
    from pfdrl_cli.learn.config import LearnerConfig

    kinds = {f.name: str(f.type) for f in dataclasses.fields(LearnerConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not raw.strip():
            raise UsageError(f"--learner: '{item}' is not KEY=VALUE (e.g. gamma=0.99)")
        if key not in kinds or key in _GRID_KEYS or key == "device":
            what = "is set by its own flag" if key in kinds else "is not a learner option"
            raise UsageError(f"--learner: '{key}' {what} (options: "
                             f"{', '.join(k for k in kinds if k not in _GRID_KEYS and k != 'device')})")
        out[key] = _coerce(key, raw.strip(), kinds[key])
    _check_device(device)
    if device != "cpu":
        out["device"] = device
    try:
        LearnerConfig.from_preset(preset, **out)  # validated once, here
    except UsageError as e:
        raise UsageError(str(e).replace("learner option ", "--learner ")) from None
    return tuple(sorted(out.items()))


def _coerce(key: str, raw: str, kind: str) -> Any:
    try:
        if kind == "int":
            return int(raw)
        if kind == "float":
            return float(raw)
    except ValueError:
        raise UsageError(f"--learner {key}: '{raw}' is not {'an integer' if kind == 'int' else 'a number'}") from None
    if key == "hidden":
        return tuple(parse_int_list(raw, "--learner hidden", minimum=1))
    return raw


def _check_same_options(out: Path, options: dict[str, Any]) -> dict[str, Any] | None:
    """Refuse to mix runs of different learner options in one --out (finished runs are skipped).

    The options to write into a new --out's OPTIONS_FILE (once the runs are planned), or None.
    """
    import json

    path = out / OPTIONS_FILE
    if path.is_file():
        try:
            before = json.loads(path.read_text())
        except (OSError, ValueError):
            raise UsageError(f"--out {out}: {OPTIONS_FILE} is unreadable; use another --out") from None
        if isinstance(before, dict) and "preset_values" not in before:  # written by pfdrl < 0.2
            if before.get("preset") == "paper":
                raise UsageError(f"--out {out}: its runs were trained with --preset paper as pfdrl < 0.2 had "
                                 "it (the cadence only, now --preset paper-cadence); --preset paper is now "
                                 "Algorithm 1 as written; use another --out")
            before = {**before, "preset_values": options["preset_values"]}
        if before != json.loads(json.dumps(options)):
            raise UsageError(f"--out {out}: its runs were trained with {json.dumps(before)}, not "
                             f"{json.dumps(options)}; use another --out")
        return None
    if out.is_dir() and any(out.rglob("resume.safetensors")):
        raise UsageError(f"--out {out}: holds runs but no {OPTIONS_FILE} (an older pfdrl, or not a compare "
                         "directory); use another --out")
    return options


def _scenarios(scenario: str | None, users: list[int] | None,
               hets: list[float | None]) -> list[tuple[str, str, int | None, float | None]]:
    """(scenario, directory label, num_users override, heterogeneity override) per grid scenario."""
    from pfdrl_cli.sim import load_scenario, preset_names

    out = []
    for u in users or [None]:  # type: ignore[list-item]
        if scenario is None and f"paper-{u}" in preset_names():
            name, override = f"paper-{u}", None
        else:
            name, override = scenario or "paper-30", u
        for h in hets:
            sc = load_scenario(name, num_users=override, heterogeneity=h)  # validated before any training
            label = sc.name if override is None else f"{sc.name}-u{override}"
            out.append((name, label + ("" if h is None else f"-h{h:g}"), override, h))
    return out


def _run_grid(cells: list[Any], out: Path, *, jobs: int | None, backend: str, address: str | None, batch: bool,
              command: str, envs: int, record: str, checkpoint_every: int, personalize: str | None,
              learner: tuple[tuple[str, Any], ...], quiet: bool,
              new_options: dict[str, Any] | None) -> tuple[list[dict[str, Any]], bool]:
    """Train the grid; (failed rows, whether a signal stopped it). `new_options`: OPTIONS_FILE's content to
    write, once the plan is made (a cell directory pfdrl may not clear refuses the command first)."""
    import json

    from pfdrl_cli.analysis.grid import Cell
    from pfdrl_cli.analysis.runner import Progress, RunProgress, execute, plan_tasks
    from pfdrl_cli.commands.common import Reporter

    tasks, done = plan_tasks(cells, out, batch_runs=batch, jobs=jobs or os.cpu_count() or 1, command=command,
                             num_envs=envs, record=record, checkpoint_every=checkpoint_every, personalize=personalize,
                             learner=learner)
    if new_options is not None:
        (out / OPTIONS_FILE).write_text(json.dumps(new_options, indent=1) + "\n")
    failed: list[dict[str, Any]] = []
    stopped = False

    def cell_id(c: Cell) -> str:  # the cell's directory under --out, as the runner names a run
        return c.run_dir(out).relative_to(out).as_posix()

    # the bar counts episodes: each run's as its worker reports them, a finished or failed run's in full
    episodes = {cell_id(c): c.episodes for c in cells}
    seen = {cell_id(c): c.episodes for c in done}
    stats = f"runs {len(done)}/{len(cells)} done, {len(tasks)} tasks"
    # stdout is the result's alone: what a backend prints meanwhile (Ray's "(raylet) A worker
    # died ..." notices) goes to stderr, so `--json` stays parseable
    with contextlib.redirect_stdout(sys.stderr), Reporter("compare", "compare", sum(episodes.values())) as progress:
        progress.begin(sum(seen.values()))
        progress.update(sum(seen.values()), stats)
        for p in execute(tasks, jobs=jobs, backend=backend, address=address):
            if isinstance(p, Progress):  # after each finished task: every row so far
                failed = [r for r in p.rows if r["status"] == "failed"]
                stopped = any(r["status"] == "interrupted" for r in p.rows)
                for r in p.rows:
                    if r["status"] in ("done", "failed"):
                        key = cell_id(Cell(**r["cell"]))
                        seen[key] = episodes[key]
                stats = f"runs {len(done) + p.done}/{len(cells)} done  running {p.running}  failed {p.failed}"
            elif isinstance(p, RunProgress):  # one run's episodes so far, reported by its worker
                seen[p.cell] = p.episodes_done
            progress.update(sum(seen.values()), stats)
    return failed, stopped


def _trajectory_figure(report: dict[str, Any], out: Path) -> list[Path]:
    """One trajectory plot of a learned PF-MADDPG episode (the last recorded one of its first seed)."""
    from pfdrl_cli.commands.replay import _export_png
    from pfdrl_cli.record import open_log

    for s in report["scenarios"].values():
        pf = s.get("pf_label")
        if not pf:
            continue
        seed = s["algorithms"][pf]["seeds"][0]
        sc_label = next(k for k, v in report["scenarios"].items() if v is s)
        run_dir = out / sc_label / pf / f"s{seed}"
        if not (run_dir / "run.mcap").exists():
            continue
        log = open_log(run_dir)
        rec = log.recorded_episodes()
        if not rec:
            continue
        target = out / f"trajectory_{sc_label}_{pf}_s{seed}_ep{rec[-1]}.png"
        _export_png(log, rec[-1], target)
        return [target]
    return []


def _render(report: dict[str, Any], out: Path, figs: list[Path], failed: list[dict[str, Any]]) -> None:
    from rich.table import Table

    for sc_label, s in report["scenarios"].items():
        t = Table(title=f"{sc_label}: average return (last 10% of episodes), 95% bootstrap CI over seeds")
        for col in ("algorithm", "seeds", "average return", "T_conv", "6a Mbit/s", "gain vs maddpg", "P(impr.)"):
            t.add_column(col)
        for label, st in s["algorithms"].items():
            fr, ce = st["final_return"], st["convergence_episode"]
            pair = s["pairs"].get(f"{label} vs maddpg")
            t.add_row(label, str(fr["n"]), f"{fr['mean']:.2f} [{fr['ci_low']:.2f}, {fr['ci_high']:.2f}]",
                      f"{ce['mean']:.0f}" if ce.get("n") else "-", f"{st['avg_rate_bps']['mean'] / 1e6:.3f}",
                      f"{100 * pair['return_gain']:+.1f}%" if pair else "", f"{pair['probability_of_improvement']:.2f}"
                      if pair else "")
        stdout.print(t)
    stdout.print(f"report: {out / 'report.md'}  ({len(figs)} figures)")
    for f in failed:
        stderr.print(f"[red]failed[/]: {f['cell']['algo']} seed {f['cell']['seed']}: {f['error']}")
