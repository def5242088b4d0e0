"""List the scenario presets with their key figures (UAVs, users, area, slots, heterogeneity)."""

from __future__ import annotations

import typer
from rich.table import Table

from pfdrl_cli.commands.common import print_json, stdout


def command(json_out: bool = typer.Option(False, "--json", help="Print the presets as JSON on stdout.")) -> None:
    from pfdrl_cli.sim import load_scenario, preset_names

    rows = [load_scenario(name) for name in preset_names()]
    if json_out:
        print_json({sc.name: sc.to_dict() for sc in rows})
        return
    table = Table(title="scenario presets")
    for col in ("name", "UAVs", "users", "area (m)", "slots", "obstacles", "heterogeneity"):
        table.add_column(col)
    for sc in rows:
        table.add_row(sc.name, str(sc.num_uavs), str(sc.num_users), f"{sc.area_m:g}", str(sc.episode_slots),
                      str(len(sc.obstacles)), f"{sc.heterogeneity:g}")
    stdout.print(table)
