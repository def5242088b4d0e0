"""List the scenario presets, or with --headroom measure how much room each leaves above `nearest`.

`pfdrl scenarios` lists every preset (UAVs, users, area, slots, obstacles, how users are placed);
`pfdrl scenarios NAME` only that one (a preset or a .toml path).

`pfdrl scenarios --headroom [NAME]` prints the headroom ladder of NAME (default: every preset)
on the standard evaluation worlds (episodes 0..W-1 of seed 1000000, as `pfdrl evaluate --policy
P --seed 1000000 --episodes W` runs them): the mean per-UAV return per episode of random, hover
and nearest; of a planner that knows each world's future and plans with eqs 1-7 over a horizon
long enough to cross the area (a LOWER bound on the optimum: it is the return of actions
actually flown); and the analytic UPPER bound (every UAV at R_max with zero energy, T per
episode). 95% confidence intervals are over the worlds. The planner takes about a minute of
CPU per scenario at 16 worlds (8 min for every preset); --no-planner skips it. With
--foresight none the planner plans on the users where they stand instead of where they will be,
as a policy that sees only positions can: the gap to the told planner is the room that only
knowing the users' moves opens.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import typer
from rich.table import Table

from pfdrl_cli.commands import complete_scenario, examples
from pfdrl_cli.commands.common import Reporter, check_range, print_json, stdout

EXAMPLES = examples("pfdrl scenarios", "pfdrl scenarios paper-45", "pfdrl scenarios smoke --headroom --worlds 4")

# The progress bar appears only once a ladder has run this long (seconds): a short one stays quiet.
_PROGRESS_AFTER_S = 2.0


def command(
    name: str | None = typer.Argument(
        None, metavar="NAME", help="A preset name or .toml path. [default: every preset]", show_default=False,
        autocompletion=complete_scenario,
    ),
    headroom: bool = typer.Option(
        False, "--headroom", help="Measure the headroom ladder (random / hover / nearest / planner / upper bound)."
    ),
    worlds: int | None = typer.Option(
        None, "--worlds", help="With --headroom: evaluation worlds (episodes 0..W-1). [default: 16]", show_default=False
    ),
    no_planner: bool = typer.Option(False, "--no-planner", help="With --headroom: skip the planner (the slow rung)."),
    horizon: int | None = typer.Option(
        None, "--horizon", help="With --headroom: the planner's horizon in slots. "
        "[default: the time to fly the area's side at half speed]"
    ),
    foresight: str = typer.Option(
        "moves", "--foresight", metavar="moves|none", help="With --headroom: what the planner knows of the users: "
        "moves (their pre-drawn moves, the ladder's lower bound on the optimum) | none (it plans on the users where "
        "they stand, as a policy that sees only positions can)."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    from pfdrl_cli.analysis.headroom import DEFAULT_WORLDS, FORESIGHTS
    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.sim import load_scenario, preset_names

    if not headroom and (worlds is not None or no_planner or horizon is not None or foresight != "moves"):
        raise UsageError("--worlds, --no-planner, --horizon and --foresight need --headroom")
    if foresight not in FORESIGHTS:
        raise UsageError(f"--foresight must be one of {', '.join(FORESIGHTS)}, got {foresight!r}")
    if no_planner and foresight != "moves":
        raise UsageError("--foresight sets the planner, which --no-planner skips: give one of them")
    if worlds is not None:
        check_range(worlds, "--worlds", lo=1, hi=10_000)
    if horizon is not None:
        check_range(horizon, "--horizon", lo=1)
    scenarios = [load_scenario(n) for n in ([name] if name is not None else preset_names())]
    if headroom:
        _headroom(scenarios, worlds=worlds or DEFAULT_WORLDS, planner=not no_planner, horizon=horizon,
                  foresight=foresight, json_out=json_out)
        return
    if json_out:
        print_json({sc.name: sc.to_dict() for sc in scenarios})
        return
    table = Table(title="scenario presets")
    for col in ("name", "UAVs", "users", "area (m)", "slots", "obstacles", "users placed"):
        table.add_column(col, no_wrap=col != "users placed")
    for sc in scenarios:
        table.add_row(sc.name, str(sc.num_uavs), str(sc.num_users), f"{sc.area_m:g}", str(sc.episode_slots),
                      str(len(sc.obstacles)), _placement(sc))
    stdout.print(table)
    for sc in scenarios:  # below the table: descriptions are long, the table stays narrow
        stdout.print(f"[bold]{sc.name}[/bold]: {sc.description}", highlight=False)


def _placement(sc: Any) -> str:
    """How the users start: uniform ("randomly distributed", the paper) or a share in hotspots."""
    if sc.heterogeneity == 0:
        return "uniform (IID)"
    moving = " moving" if any(h.drifts for h in sc.hotspots) else ""
    return f"{sc.heterogeneity:.0%} in{moving} hotspots"


def _headroom(scenarios: list[Any], *, worlds: int, planner: bool, horizon: int | None, foresight: str,
              json_out: bool) -> None:
    from pfdrl_cli.analysis.headroom import EVAL_SEED, PlannerConfig, ladder

    cfg = PlannerConfig(horizon=horizon, foresight=foresight) if planner else None
    results: dict[str, Any] = {}
    t0 = time.perf_counter()
    for sc in scenarios:
        with contextlib.ExitStack() as stack:
            progress: Reporter | None = None
            for ev in ladder(sc, worlds=worlds, planner=cfg):
                if ev["kind"] == "ladder":
                    results[sc.name] = ev["result"]
                    continue
                if progress is None:  # the total (environment steps of every rung) comes with the first event
                    progress = stack.enter_context(Reporter("scenarios --headroom", f"headroom {sc.name}",
                                                            ev["total"], unit="step", transient=True,
                                                            show_after_s=_PROGRESS_AFTER_S))
                progress.update(ev["done"], f"{sc.name}: {ev['stage']}", label=f"headroom {sc.name}: {ev['stage']}")
    if json_out:
        print_json({"seed": EVAL_SEED, "worlds": worlds, "wall_s": time.perf_counter() - t0, "scenarios": results})
        return
    table = render_table(results, worlds=worlds, seed=EVAL_SEED)
    table.caption = f"wall time {time.perf_counter() - t0:.0f} s"
    stdout.print(table)


def render_table(results: dict[str, Any], *, worlds: int, seed: int) -> Table:
    """Per scenario, one row per rung: mean return +- half its 95% CI, share of the bound, gain over nearest."""
    table = Table(title=f"headroom: mean return per UAV per episode ± half its 95% CI, {worlds} evaluation worlds "
                        f"(seed {seed}); the planner is a lower bound on the optimum, the upper bound analytic")
    for col in ("scenario", "rung", "return", "of bound", "vs nearest"):
        table.add_column(col, justify="left" if col in ("scenario", "rung") else "right", no_wrap=True)
    for name, res in results.items():
        rungs = res["rungs"]
        near = rungs["nearest"]["mean"]
        for i, (rung, r) in enumerate(rungs.items()):
            if rung == "planner":  # paired over worlds, with its own CI
                g = res["planner_gain_over_nearest"]
                vs = f"{g['mean']:+.1%} ± {(g['ci_high'] - g['ci_low']) / 2:.1%}"
            else:
                vs = "" if rung == "nearest" else f"{r['mean'] / near - 1:+.1%}"
            ret = f"{r['mean']:.1f}"
            if rung != "upper_bound":
                ret += f" ± {(r['ci_high'] - r['ci_low']) / 2:.1f}"
            label = rung.replace("_", " ")
            if rung == "planner" and res["planner"]["foresight"] == "none":
                label += " (no foresight)"
            table.add_row(name if i == 0 else "", label, ret, f"{r['of_bound']:.2f}", vs,
                          end_section=rung == "upper_bound")
    return table
