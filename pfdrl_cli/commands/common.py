"""Helpers shared by the command modules: JSON output, rich consoles, value parsing."""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np
from rich.console import Console

from pfdrl_cli.errors import UsageError

# Results on stdout, progress and tables for humans on stderr when --json is given.
stdout = Console()
stderr = Console(stderr=True)


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def print_json(obj: Any) -> None:
    """Machine-readable output: exactly one JSON document on stdout, nothing else."""
    sys.stdout.write(json.dumps(obj, default=_default, indent=2) + "\n")
    sys.stdout.flush()


def parse_int_list(value: str, option: str, minimum: int = 1) -> list[int]:
    out = []
    for part in value.split(","):
        part = part.strip()
        try:
            v = int(part)
        except ValueError:
            raise UsageError(f"{option}: '{part}' is not an integer (expected a list like 30,45)") from None
        if v < minimum:
            raise UsageError(f"{option}: {v} must be >= {minimum}")
        out.append(v)
    if not out:
        raise UsageError(f"{option}: empty list")
    return out


def parse_float_list(value: str, option: str, lo: float, hi: float) -> list[float]:
    out = []
    for part in value.split(","):
        part = part.strip()
        try:
            v = float(part)
        except ValueError:
            raise UsageError(f"{option}: '{part}' is not a number (expected a comma-separated list)") from None
        if not lo <= v <= hi:
            raise UsageError(f"{option}: {v} must be in [{lo}, {hi}]")
        out.append(v)
    if not out:
        raise UsageError(f"{option}: empty list")
    return out


def check_range(value: float | int, option: str, lo: float | None = None, hi: float | None = None) -> None:
    if lo is not None and value < lo:
        raise UsageError(f"{option} must be >= {lo} (got {value})")
    if hi is not None and value > hi:
        raise UsageError(f"{option} must be <= {hi} (got {value})")
