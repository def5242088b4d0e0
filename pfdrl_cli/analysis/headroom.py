"""The headroom ladder of a scenario: how much room it leaves above the `nearest` heuristic.

On the standard evaluation worlds (`pfdrl_cli.rollout.EVAL_SEED`), the mean per-UAV return per
episode (the sum of eq 7's rewards, as `pfdrl evaluate` reports it) of

- `random`, `hover`, `nearest`: the baselines, rolled out exactly as `pfdrl evaluate --policy`
  does (same worlds, same random-policy stream, same batching), so the numbers agree;
- `planner`: a receding-horizon planner that is told each world's future (the users'
  pre-drawn steps) and plans with eqs 1-7. Its return is the return of the actions it actually
  flies in the real simulator, so it is a **lower bound on the optimum** of each world (the best
  action sequence does at least as well), whatever shortcuts its internal model takes;
- `upper bound`: every UAV at R_max with zero energy and no penalty in every slot, T per episode
  (T * min(N, M) / N if there are fewer users than UAVs: a UAV without a user earns nothing).
  Eq 7 cannot exceed it (R_n <= R_max by eqs 2-3 with B shared, energies and penalties >= 0),
  so it is an **analytic upper bound on the optimum**.

The optimum lies between the planner and the upper bound. Library code: `ladder` yields
progress events and a final result, and never prints.

The planner: every `replan_every` slots each UAV in turn (coordinate ascent, `rounds` passes,
the others holding their current plans) picks the plan that maximises eq 7's team reward summed
over the next `horizon` slots: "fly in one of `directions` directions at one of `speeds` (as a
fraction of v_max) for d slots, then hover" with d in 1, 2, 4, ... up to the horizon, "hover",
or "keep flying the current plan". The horizon defaults to the time to fly the area's side at
half speed (`default_horizon`), so a plan can reach any point a useful move goes to. The rates
of a plan are evaluated at `eval_points` slots spread over the horizon (each standing for the
slots since the previous one); its moves are predicted with the area clip only, and each flown
slot goes through the map shield (`pfdrl_cli.sim.shield`) as learned policies' actions do. All
candidate plans of all worlds are evaluated in one batched `physics.serve` call per UAV and pass.

`foresight = "none"` plans with the users where they stand at each planning instead of where
they will be: what a policy that sees only positions (o_n, section III-A-1) can plan on. The gap
between the two planners is the room that only knowing the users' moves opens; the ladder's
`planner` rung is the told one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from pfdrl_cli.rollout import EVAL_SEED, episode_seeds, run_policy_episodes
from pfdrl_cli.sim import POLICIES, UavMecEnv
from pfdrl_cli.sim import physics as ph
from pfdrl_cli.sim.scenario import Scenario
from pfdrl_cli.sim.shield import shield_actions

BASELINES = ("random", "hover", "nearest")
RUNGS = (*BASELINES, "planner", "upper_bound")
FORESIGHTS = ("moves", "none")  # PlannerConfig.foresight
DEFAULT_WORLDS = 16
# The random policy's stream, as `pfdrl evaluate --policy random --seed S` draws it.
_POLICY_STREAM = 0x706F6C


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's menu and budget (see the module docstring). Validated by the CLI."""

    horizon: int | None = None  # slots; None: default_horizon(scenario)
    replan_every: int = 5  # slots flown between two plannings
    rounds: int = 1  # coordinate-ascent passes over the UAVs per planning (the first planning: one more)
    directions: int = 12
    speeds: tuple[float, ...] = (0.2, 0.5, 1.0)  # fractions of v_max
    eval_points: int = 10  # slots of the horizon at which a plan's rates are computed
    worlds_per_batch: int = 16  # worlds planned together (memory: ~K * eval_points * M * N floats per world)
    foresight: str = "moves"  # moves: told the users' pre-drawn moves | none: plans on the users where they stand


def default_horizon(sc: Scenario) -> int:
    """Slots to fly the area's side L at half speed (>= the time to cross the distances involved)."""
    return max(1, math.ceil(sc.area_m / (0.5 * sc.uav_speed_max_mps * sc.slot_s)))


def upper_bound(sc: Scenario) -> float:
    """Eq 7's per-UAV return per episode with every UAV at R_max, zero energy, no penalty."""
    return sc.episode_slots * min(sc.num_uavs, sc.num_users) / sc.num_uavs


def world_seeds(worlds: int, seed: int = EVAL_SEED, first: int = 0) -> np.ndarray:
    """Env seeds of the evaluation worlds first .. first + worlds - 1."""
    return episode_seeds(seed, first, worlds)


# ---------------------------------------------------------------------------------------------
# baselines, as `pfdrl evaluate --policy NAME --seed S --episodes W` runs them


def baseline_returns(sc: Scenario, policy: str, worlds: int, seed: int = EVAL_SEED) -> np.ndarray:
    """[W] per-world mean per-UAV return of a baseline on worlds 0 .. W-1 of run `seed`."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, _POLICY_STREAM]))
    base = POLICIES[policy]

    def policy_fn(obs: np.ndarray, t: int) -> np.ndarray:
        return base(obs, sc, rng)  # the baselines read positions only

    out: list[float] = []
    for event in run_policy_episodes(sc, policy_fn, episodes=worlds, num_envs=min(worlds, 16), seed=seed,
                                     writer=None, phase="eval"):
        out.extend(float(np.mean(s["return"])) for s in event["summaries"])
    return np.asarray(out)


# ---------------------------------------------------------------------------------------------
# the planner


def plan_menu(sc: Scenario, cfg: PlannerConfig, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidate plans: actions [K, 2] (unit-disc units) and the slots each is flown [K]; plan 0 hovers."""
    angles = np.linspace(0.0, 2.0 * np.pi, cfg.directions, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    durations = sorted({min(2**i, horizon) for i in range(max(1, horizon).bit_length() + 1)})
    acts, slots = [np.zeros((1, 2))], [np.zeros(1)]
    for speed in cfg.speeds:
        for d in durations:
            acts.append(speed * unit)
            slots.append(np.full(cfg.directions, float(d)))
    return np.concatenate(acts), np.concatenate(slots)


def _eval_slots(H: int, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Slots h in 1..H at which a plan's rates are computed, and how many slots each stands for."""
    h = np.unique(np.round(np.linspace(1, H, min(points, H))).astype(np.int64))
    weight = np.diff(np.concatenate([[0], h])).astype(np.float64)
    return h, weight


def _plan_values(uav_xy: np.ndarray, act: np.ndarray, left: np.ndarray, n: int, cand: np.ndarray,
                 cand_slots: np.ndarray, users: np.ndarray, h: np.ndarray, weight: np.ndarray,
                 sc: Scenario) -> np.ndarray:
    """[E, K]: eq 7's team reward over the horizon if UAV n flies candidate k and every other UAV
    j keeps its plan (act [E, N, 2] for left [E, N] more slots, then hover).

    cand [E, K, 2], cand_slots [E, K] (per world: the last candidate is UAV n's current plan);
    users [E, P, M, 2] the users' positions at the evaluation slots h [P] (weights [P]).
    """
    E, K = cand.shape[:2]
    N, P = sc.num_uavs, len(h)
    a = np.broadcast_to(act[:, None], (E, K, N, 2)).copy()
    a[:, :, n] = cand
    slots = np.broadcast_to(left[:, None], (E, K, N)).copy()
    slots[:, :, n] = cand_slots
    step_m = sc.uav_speed_max_mps * sc.slot_s
    flown = np.minimum(h[None, None, :, None], slots[:, :, None, :])  # [E, K, P, N] slots flown by then
    pos = np.clip(uav_xy[:, None, None] + a[:, :, None] * (step_m * flown[..., None]), 0.0, sc.area_m)
    # float32 halves the memory traffic of the batched eqs 1-3; the flown slots are simulated in float64
    pos = pos.astype(np.float32)
    u = np.broadcast_to(users[:, None].astype(np.float32), (E, K, P) + users.shape[2:])
    _, rate, _ = ph.serve(pos.reshape(-1, N, 2), u.reshape(-1, sc.num_users, 2), sc)
    rate_part = ph.rate_reward(rate, sc).mean(axis=1).reshape(E, K, P) @ weight
    e_flight = ph.flight_energy_j(np.hypot(a[..., 0], a[..., 1]) * step_m, sc)  # [E, K, N] per slot flown
    return rate_part - (e_flight / sc.energy_max_j * np.minimum(slots, h[-1])).mean(axis=2)


def planner_batch(sc: Scenario, env_seeds: np.ndarray, cfg: PlannerConfig) -> Iterator[dict[str, Any]]:
    """Run the planner on the worlds `env_seeds` [E] together; yields {"kind": "slot", "t"} after
    each slot and finally {"kind": "returns", "returns": [E] per-world mean per-UAV return}."""
    E, N, T = len(env_seeds), sc.num_uavs, sc.episode_slots
    env = UavMecEnv(sc, E, seed=EVAL_SEED)
    env.reset(env_seeds=env_seeds)
    horizon = cfg.horizon if cfg.horizon is not None else default_horizon(sc)
    menu_a, menu_slots = plan_menu(sc, cfg, horizon)
    act = np.zeros((E, N, 2))  # each UAV's plan: fly act for `left` more slots, then hover
    left = np.zeros((E, N))
    total = np.zeros(E)
    rows = np.arange(E)
    for t in range(T):
        if t % cfg.replan_every == 0:
            H = min(horizon, T - t)
            h, weight = _eval_slots(H, cfg.eval_points)
            users = _future_users(env, t, h, sc) if cfg.foresight == "moves" else _standing_users(env, h)
            for _ in range(cfg.rounds + (t == 0)):
                for n in range(N):
                    cand = np.concatenate([np.broadcast_to(menu_a, (E,) + menu_a.shape), act[:, None, n]], axis=1)
                    cand_slots = np.concatenate([np.broadcast_to(menu_slots, (E, len(menu_slots))),
                                                 left[:, None, n]], axis=1)
                    best = _plan_values(np.array(env.uav_xy), act, left, n, cand, cand_slots, users, h, weight,
                                        sc).argmax(axis=1)
                    act[:, n] = cand[rows, best]
                    left[:, n] = cand_slots[rows, best]
        flying = np.where((left > 0)[..., None], act, 0.0)
        _, reward, _, _ = env.step(shield_actions(np.array(env.uav_xy), flying, sc))
        left = np.maximum(left - 1, 0)
        total += reward.mean(axis=1)
        yield {"kind": "slot", "t": t + 1}
    yield {"kind": "returns", "returns": total}


def _future_users(env: UavMecEnv, t: int, h: np.ndarray, sc: Scenario) -> np.ndarray:
    """[E, P, M, 2] the users' positions after slots t + h - 1 (they move before slot t + h - 1's rates)."""
    steps = env.user_step_m
    u = np.array(env.user_xy)
    out = np.empty((env.num_envs, len(h)) + u.shape[1:])
    j = 0
    for k in range(1, int(h[-1]) + 1):
        u = ph.move_users(u, steps[:, t + k - 1], sc.area_m)
        if k == h[j]:
            out[:, j] = u
            j += 1
    return out


def _standing_users(env: UavMecEnv, h: np.ndarray) -> np.ndarray:
    """[E, P, M, 2] the users where they are now, at each of the P evaluation slots (no foresight)."""
    u = np.array(env.user_xy)
    return np.repeat(u[:, None], len(h), axis=1)


# ---------------------------------------------------------------------------------------------
# the ladder


def mean_ci(values: np.ndarray, confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean over worlds with its Student-t confidence interval (the interval is the mean alone for < 2 worlds)."""
    x = np.asarray(values, dtype=np.float64)
    m = float(x.mean())
    if len(x) < 2 or np.all(x == x[0]):
        return m, m, m
    half = float(stats.t.ppf(0.5 + confidence / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))
    return m, m - half, m + half


def ladder(sc: Scenario, *, worlds: int = DEFAULT_WORLDS, seed: int = EVAL_SEED,
           planner: PlannerConfig | None = PlannerConfig()) -> Iterator[dict[str, Any]]:
    """The headroom ladder on worlds 0 .. worlds-1 of run `seed` (default: the evaluation worlds).

    Yields {"kind": "progress", "stage", "done", "total"} events and finally {"kind": "ladder",
    "result": {...}}; `planner=None` skips the planner. Progress counts steps of about equal cost:
    one per baseline (all worlds at once) and one per planned slot of each batch of worlds.
    """
    T = sc.episode_slots
    batches = -(-worlds // planner.worlds_per_batch) if planner is not None else 0
    total = len(BASELINES) + batches * T
    done = 0
    t0 = time.perf_counter()
    per_world: dict[str, np.ndarray] = {}
    for name in BASELINES:
        yield {"kind": "progress", "stage": name, "done": done, "total": total}
        per_world[name] = baseline_returns(sc, name, worlds, seed)
        done += 1
    horizon = None
    if planner is not None:
        horizon = planner.horizon if planner.horizon is not None else default_horizon(sc)
        seeds = world_seeds(worlds, seed)
        parts = []
        for start in range(0, worlds, planner.worlds_per_batch):
            batch = seeds[start : start + planner.worlds_per_batch]
            for ev in planner_batch(sc, batch, planner):
                if ev["kind"] == "returns":
                    parts.append(ev["returns"])
                else:
                    yield {"kind": "progress", "stage": "planner", "done": done + ev["t"], "total": total}
            done += T
        per_world["planner"] = np.concatenate(parts)
    yield {"kind": "progress", "stage": "done", "done": total, "total": total}
    bound = upper_bound(sc)
    rungs: dict[str, dict[str, Any]] = {}
    for name, values in per_world.items():
        m, lo, hi = mean_ci(values)
        rungs[name] = {"mean": m, "ci_low": lo, "ci_high": hi, "of_bound": m / bound,
                       "per_world": values.tolist()}
    rungs["upper_bound"] = {"mean": bound, "ci_low": bound, "ci_high": bound, "of_bound": 1.0,
                            "per_world": [bound] * worlds}
    result: dict[str, Any] = {
        "scenario": sc.name,
        "worlds": worlds,
        "seed": seed,
        "episode_slots": T,
        "rungs": rungs,
        "wall_s": time.perf_counter() - t0,
    }
    if planner is not None:
        near = rungs["nearest"]["mean"]
        gain = (per_world["planner"] - per_world["nearest"]) / abs(near)
        g, glo, ghi = mean_ci(gain)
        result["planner_gain_over_nearest"] = {"mean": g, "ci_low": glo, "ci_high": ghi}
        result["planner"] = {"horizon": horizon, "foresight": planner.foresight,
                             "replan_every": planner.replan_every, "rounds": planner.rounds,
                             "directions": planner.directions, "speeds": list(planner.speeds),
                             "eval_points": planner.eval_points}
    yield {"kind": "ladder", "result": result}


def run_ladder(sc: Scenario, **kwargs: Any) -> dict[str, Any]:
    """`ladder` without the progress events: the result dict."""
    for ev in ladder(sc, **kwargs):
        if ev["kind"] == "ladder":
            return ev["result"]
    raise AssertionError("ladder ended without a result")  # pragma: no cover


__all__ = ["BASELINES", "DEFAULT_WORLDS", "EVAL_SEED", "FORESIGHTS", "PlannerConfig", "RUNGS", "baseline_returns",
           "default_horizon", "ladder", "mean_ci", "plan_menu", "planner_batch", "run_ladder", "upper_bound",
           "world_seeds"]
