"""Tidy tables from a run for pandas / R users: slots (one row per slot per UAV), episodes, train,
and evaluations (the greedy evaluations during training, phase eval: one row per episode per UAV,
with the training episodes it followed and its world; their recorded slots are in `slots` under
their own episode numbers).

Values keep the log's precision: positions are the log's decimetres / 10 (float64), the slot
fields the log holds as float32 stay float32, episode and train metrics are float64. CSV prints
each value as the shortest text that reads back to the same value of its own dtype (numpy's
repr: `0.1` for the float32 nearest 0.1, not `0.10000000149011612`), so positions have exactly
one decimal (`1.7`, never `1.7000000000000002`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pfdrl_cli.analysis.api import Run
from pfdrl_cli.errors import UsageError
from pfdrl_cli.record.schema import POSITION_M, quantise_xy

CSV_CHUNK_ROWS = 65536  # rows formatted at a time: bounded memory for long runs
UNITS_PER_M = round(1 / POSITION_M)  # 10: the log holds positions in decimetres


def tables(run: Run) -> dict[str, dict[str, np.ndarray]]:
    """Column dicts: `slots` [one row per (episode, t, uav)], `episodes` [one per (episode, uav)],
    `evaluations` [one per (greedy evaluation episode, uav)], `train`."""
    N = run.scenario.num_uavs
    out: dict[str, dict[str, np.ndarray]] = {}
    with_slots = run.recorded_episodes + (run._log.recorded_evaluations() if run._log is not None else [])
    if with_slots:
        cols: dict[str, list[np.ndarray]] = {k: [] for k in (
            "episode", "t", "uav", "x_m", "y_m", "action_x", "action_y", "reward", "rate_bps", "users_served",
            "energy_flight_j", "energy_compute_j", "violations")}
        for k in with_slots:
            st = run.episode_slots(k)
            # the logged integer decimetres (quantise_xy recovers them exactly from d * 0.1) over 10:
            # the float64 nearest d / 10, which prints as d / 10 with one decimal
            xy_m = quantise_xy(st["uav_xy"]) / UNITS_PER_M
            T = st["reward"].shape[0]
            served = np.stack([(st["served"] == n).sum(axis=1) for n in range(N)], axis=1)  # [T, N]
            cols["episode"].append(np.full(T * N, k))
            cols["t"].append(np.repeat(np.arange(T), N))
            cols["uav"].append(np.tile(np.arange(N), T))
            cols["x_m"].append(xy_m[..., 0].ravel())
            cols["y_m"].append(xy_m[..., 1].ravel())
            cols["action_x"].append(st["action"][..., 0].ravel())
            cols["action_y"].append(st["action"][..., 1].ravel())
            for name in ("reward", "rate_bps", "energy_flight_j", "energy_compute_j", "violations"):
                cols[name].append(st[name].ravel())
            cols["users_served"].append(served.ravel())
        out["slots"] = {k: np.concatenate(v) for k, v in cols.items()}
    K = len(run.episodes)
    if K:
        s = run.summaries
        out["episodes"] = {
            "episode": np.repeat(run.episodes, N), "uav": np.tile(np.arange(N), K),
            "return": s["return"].ravel(), "energy_j": s["energy_j"].ravel(), "violations": s["violations"].ravel(),
            "avg_rate_bps": np.repeat(s["avg_rate_bps"], N), "env_seed": np.repeat(s["env_seed"], N),
            "local_return": s["local_return"].ravel(),
        }
    evs = run._log.evaluations() if run._log is not None else []
    if evs:
        P = len(evs)
        out["evaluations"] = {
            "episode": np.repeat([e["episode"] for e in evs], N), "uav": np.tile(np.arange(N), P),
            "trained_episodes": np.repeat([e["trained_episodes"] for e in evs], N),
            "world": np.repeat([e["world"] for e in evs], N),
            "return": np.ravel([e["return"] for e in evs]), "energy_j": np.ravel([e["energy_j"] for e in evs]),
            "violations": np.ravel([e["violations"] for e in evs]),
            "avg_rate_bps": np.repeat([e["avg_rate_bps"] for e in evs], N),
            "env_seed": np.repeat([e["env_seed"] for e in evs], N),
            "local_return": np.ravel([e["local_return"] or [np.nan] * N for e in evs]),
        }
    if run.train:
        tr = run.train
        Kt = len(tr["episode"])
        # one row per episode and UAV: a per-agent metric [Kt, N] gives each UAV its own value,
        # a per-episode one [Kt] is repeated on the episode's N rows (api.Run.train's two shapes)
        out["train"] = {"episode": np.repeat(tr["episode"], N), "uav": np.tile(np.arange(N), Kt)}
        for name, v in tr.items():
            if name != "episode":
                out["train"][name] = v.ravel() if v.ndim == 2 else np.repeat(v, N)
    return out


def export(run: Run, out_dir: Path, fmt: str) -> list[Path]:
    if fmt not in ("csv", "parquet"):
        raise UsageError(f"--format must be csv or parquet (got {fmt!r})")
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: is a file, expected a directory")
    tabs = tables(run)
    if fmt == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise UsageError("--format parquet needs pyarrow: pip install 'pfdrl[parquet]'") from None
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, cols in tabs.items():
        path = out_dir / f"{name}.{fmt}"
        if fmt == "parquet":
            pq.write_table(pa.table({k: np.asarray(v) for k, v in cols.items()}), path)
        else:
            write_csv(path, cols)
        paths.append(path)
    return paths


def csv_text(values: np.ndarray) -> np.ndarray:
    """Each value as the shortest text that reads back to it in its own dtype (numpy's repr:
    shortest round-trip digits, float32 ones for float32); integers as they are."""
    values = np.asarray(values)
    if values.dtype.kind not in "fiu":
        raise TypeError(f"no CSV text for dtype {values.dtype}")
    return values.astype(str)


def write_csv(path: Path, cols: dict[str, np.ndarray]) -> None:
    """A header line and one line per row; every column is numeric, so nothing needs quoting."""
    keys = list(cols)
    n = len(cols[keys[0]]) if keys else 0
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(keys) + "\n")
        for start in range(0, n, CSV_CHUNK_ROWS):
            text = [csv_text(cols[k][start:start + CSV_CHUNK_ROWS]).tolist() for k in keys]
            f.write("".join(",".join(row) + "\n" for row in zip(*text, strict=True)))
