"""Tidy tables from a run for pandas / R users: slots (one row per slot per UAV), episodes, train."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pfdrl_cli.analysis.api import Run
from pfdrl_cli.errors import UsageError


def tables(run: Run) -> dict[str, dict[str, np.ndarray]]:
    """Column dicts: `slots` [one row per (episode, t, uav)], `episodes` [one per (episode, uav)], `train`."""
    N = run.scenario.num_uavs
    out: dict[str, dict[str, np.ndarray]] = {}
    if run.recorded_episodes:
        cols: dict[str, list[np.ndarray]] = {k: [] for k in (
            "episode", "t", "uav", "x_m", "y_m", "action_x", "action_y", "reward", "rate_bps", "users_served",
            "energy_flight_j", "energy_compute_j", "violations")}
        for k in run.recorded_episodes:
            st = run.episode_slots(k)
            T = st["reward"].shape[0]
            served = np.stack([(st["served"] == n).sum(axis=1) for n in range(N)], axis=1)  # [T, N]
            cols["episode"].append(np.full(T * N, k))
            cols["t"].append(np.repeat(np.arange(T), N))
            cols["uav"].append(np.tile(np.arange(N), T))
            cols["x_m"].append(st["uav_xy"][..., 0].ravel())
            cols["y_m"].append(st["uav_xy"][..., 1].ravel())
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
        }
    if run.train:
        tr = run.train
        Kt = len(tr["episode"])
        out["train"] = {
            "episode": np.repeat(tr["episode"], N), "uav": np.tile(np.arange(N), Kt),
            "critic_loss": tr["critic_loss"].ravel(), "actor_loss": tr["actor_loss"].ravel(),
            "alpha": tr["alpha"].ravel(), "noise_std": np.repeat(tr["noise_std"], N),
            "comm_bytes": np.repeat(tr["comm_bytes"], N),
        }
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
            keys = list(cols)
            n = len(cols[keys[0]])
            with open(path, "w") as f:
                f.write(",".join(keys) + "\n")
                rows = np.column_stack([np.asarray(cols[k], dtype=object) for k in keys]) if n else None
                for row in rows if rows is not None else ():
                    f.write(",".join(_fmt(v) for v in row) + "\n")
        paths.append(path)
    return paths


def _fmt(v: object) -> str:
    if isinstance(v, float | np.floating):
        return repr(float(v))
    return str(v)
