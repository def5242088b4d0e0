"""`replay --verify`: re-simulate logged episodes from (scenario, env_seed, logged actions).

The re-simulated values go through exactly the quantisation the writer applied
(`schema.quantise_step`), so "bit-identical" means every logged bit matches: positions at the
logged fixed-point precision, float32 fields bit for bit, and the episode summaries (float64)
exactly, since writer and verifier compute them with the same function in the same order.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pfdrl_cli.errors import UsageError
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.reader import RunLog
from pfdrl_cli.sim import UavMecEnv

# Compared in the simulator's slot order, so the first field named is the earliest divergence.
FIELD_ORDER = [
    "uav_xy",
    "violations",
    "user_xy",
    "served",
    "rate_bps",
    "energy_flight_j",
    "energy_compute_j",
    "reward",
]


def _first_diff(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    a, b = np.asarray(a), np.asarray(b)
    bad = np.argwhere(a != b)
    idx = tuple(int(i) for i in bad[0]) if len(bad) else ()
    return {
        "index": list(idx),
        "logged": a[idx].item() if idx else None,
        "resimulated": b[idx].item() if idx else None,
        "count": int(len(bad)),
    }


def verify_episode(log: RunLog, episode: int) -> dict[str, Any]:
    """{"episode", "ok", "slots", and when not ok: "slot" (None for a summary field), "field",
    "fields" (all differing at that slot), "detail"}."""
    sc = log.scenario
    ep = log.episode(episode)
    if episode not in log.recorded_episodes() and episode not in log.recorded_evaluations():
        raise UsageError(
            f"{log.path}: episode {episode} has no complete recorded slots to verify "
            f"(logged with --record {log.metadata.get('record', '?')})"
        )
    logged = log.steps(episode, raw=True)
    T = len(logged["t"])
    result: dict[str, Any] = {"episode": int(episode), "env_seed": ep["env_seed"], "slots": T, "ok": True}

    def fail(slot: int | None, fields: list[str], detail: dict[str, Any]) -> dict[str, Any]:
        result.update(ok=False, slot=slot, field=fields[0], fields=fields, detail=detail)
        return result

    if not np.array_equal(logged["t"], np.arange(T)):
        return fail(int(np.argmax(logged["t"] != np.arange(T))), ["t"], {"note": "slot numbers out of order"})
    env = UavMecEnv(sc, 1)
    env.reset(env_seeds=[ep["env_seed"]])
    for name, resim in (("initial_uav_xy", env.uav_xy[0]), ("initial_user_xy", env.user_xy[0])):
        got, want = S.quantise_xy(ep[name]), S.quantise_xy(resim)
        if not np.array_equal(got, want):
            return fail(None, [name], _first_diff(got, want))
    keep: dict[str, list[np.ndarray]] = {
        k: [] for k in ("reward", "rate_bps", "energy_flight_j", "energy_compute_j", "violations")
    }
    for t in range(T):
        action = logged["action"][t][None]  # float32, exactly what the original env.step received
        _, reward, _, info = env.step(action)
        q = S.quantise_step(
            env.uav_xy[0],
            env.user_xy[0],
            action[0],
            reward[0],
            info["rate_bps"][0],
            info["served"][0],
            info["energy_flight_j"][0],
            info["energy_compute_j"][0],
            info["violations"][0],
        )
        differ = [f for f in FIELD_ORDER if not np.array_equal(logged[f][t], q[f])]
        if differ:
            return fail(t, differ, _first_diff(logged[differ[0]][t], q[differ[0]]))
        keep["reward"].append(reward[0])
        for k in ("rate_bps", "energy_flight_j", "energy_compute_j", "violations"):
            keep[k].append(info[k][0])
    arrays = {k: np.asarray(v) for k, v in keep.items()}
    summ = S.episode_summary(arrays["reward"], arrays["rate_bps"], arrays["energy_flight_j"],
                             arrays["energy_compute_j"], arrays["violations"], sc)
    # local_return: logs before the field have none to check
    checked = ("return", "avg_rate_bps", "energy_j", "violations") + (("local_return",) if ep["local_return"] else ())
    for name in checked:
        got, want = np.asarray(ep[name]), np.asarray(summ[name])
        if got.shape != want.shape or not np.array_equal(got, want):
            return fail(
                None, [name], _first_diff(got, want) if got.shape == want.shape else {"note": "shape"}
            )
    return result


def verify_log(log: RunLog, episodes: list[int] | None = None) -> dict[str, Any]:
    """Verify the given episodes (default: every recorded one, greedy evaluations during training
    included: they re-simulate from their env_seed and logged actions like any episode)."""
    todo = log.recorded_episodes() + log.recorded_evaluations() if episodes is None else episodes
    if not todo:
        raise UsageError(
            f"{log.path}: no episode has recorded slots to verify "
            f"(logged with --record {log.metadata.get('record', '?')})"
        )
    results = [verify_episode(log, k) for k in todo]
    failed = [r for r in results if not r["ok"]]
    return {
        "ok": not failed,
        "verified": len(results),
        "failed": len(failed),
        "results": results,
        "truncated": log.truncated,
    }
