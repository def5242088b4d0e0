"""CLI command modules, one per command; `register_all` adds those that exist to the app."""

from __future__ import annotations

import importlib

import typer

# (module, command name); a module defines `def command(...)` with Typer annotations.
COMMANDS = [
    ("train", "train"),
    ("evaluate", "evaluate"),
    ("compare", "compare"),
    ("replay", "replay"),
    ("info", "info"),
    ("scenarios", "scenarios"),
    ("export", "export"),
]


def register_all(app: typer.Typer) -> None:
    for module, name in COMMANDS:
        try:
            mod = importlib.import_module(f"pfdrl_cli.commands.{module}")
        except ModuleNotFoundError as e:
            if e.name == f"pfdrl_cli.commands.{module}":
                continue  # not built yet
            raise
        app.command(name=name, help=mod.__doc__, no_args_is_help=getattr(mod, "NO_ARGS_IS_HELP", False))(mod.command)
