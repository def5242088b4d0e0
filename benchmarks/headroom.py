"""How far above `nearest` can a policy get on a scenario? Two references, on the evaluation worlds.

1. A **model-based planner** (receding horizon, eqs 1-7 exactly, the users' future steps
   known): every slot, each UAV in turn (two rounds of coordinate ascent, the others holding
   their current plan, starting from `nearest`'s action for one slot) picks one of 257 plans,
   "fly in one of 16 directions at 0.05 / 0.1 / 0.2 / 0.35 v_max for 1 / 3 / 6 / 12 slots, then
   hover" or "hover", by eq 7's team reward summed over the next `--horizon` slots; the first
   slot of the best plan is flown through the map shield, as learned policies are. Beyond the
   first slot the plans' moves are predicted with the area clip only (no obstacle refusal or
   6b check; the shield keeps the flown slot legal). It knows what no policy can (the users'
   future moves) but plans with a coarse menu, so it is a reference level, not an upper bound.
2. A **placement search**: at sampled slots of `nearest`'s own trajectory, UAV positions for that
   slot's users that raise eq 7's team reward with flight free (three rounds of coordinate
   ascent on a 5 m grid from `nearest`'s positions, which stay where no grid point is better;
   6b and the obstacles' safe zones kept). It shows how much better the positions could be
   with travel free; the best placement is at least this good (the search is local), so it is
   neither a bound nor a plan, only the size of the prize that travel has to pay for.

`python benchmarks/headroom.py [--scenario paper-45] [--worlds 4] [--first 0] [--horizon 20]`
(about 15 minutes per 8 worlds at horizon 20 on one core; `--worlds 8 --first 0` and
`--worlds 8 --first 8` side by side cover the 16 evaluation worlds; docs/learners.md has them).
The worlds are episodes first .. first + worlds - 1 of `pfdrl evaluate --seed 1000000`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pfdrl_cli.rollout import episode_seeds
from pfdrl_cli.sim import UavMecEnv, load_scenario
from pfdrl_cli.sim import physics as ph
from pfdrl_cli.sim.baselines import nearest_policy
from pfdrl_cli.sim.scenario import Scenario
from pfdrl_cli.sim.shield import shield_actions

EVAL_SEED = 1_000_000  # the --seed of the greedy evaluations in docs/learners.md


def plans() -> tuple[np.ndarray, np.ndarray]:
    """The menu: actions [K, 2] and how many slots each is flown before hovering [K]."""
    angles = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    acts, slots = [np.zeros((1, 2))], [np.zeros(1)]
    for speed in (0.05, 0.1, 0.2, 0.35):
        for k in (1, 3, 6, 12):
            acts.append(speed * unit)
            slots.append(np.full(16, k))
    return np.concatenate(acts), np.concatenate(slots)


def plan_values(env: UavMecEnv, act: np.ndarray, slots: np.ndarray, n: int, users: np.ndarray,
                menu: tuple[np.ndarray, np.ndarray], sc: Scenario) -> np.ndarray:
    """[E, K]: eq 7's team reward over the horizon if UAV n flies plan k and every other UAV j
    flies its current plan (action act [E, N, 2] for slots [E, N] slots, then hover)."""
    cand, dur = menu
    E, K, N, H = env.num_envs, len(cand), sc.num_uavs, users.shape[1]
    uav = env.uav_xy
    a = np.broadcast_to(act[:, None], (E, K, N, 2)).copy()
    a[:, :, n] = cand[None]
    a = shield_actions(np.repeat(uav, K, axis=0), a.reshape(E * K, N, 2), sc).reshape(E, K, N, 2)
    plan_slots = np.broadcast_to(slots[:, None], (E, K, N)).copy()
    plan_slots[:, :, n] = dur[None]
    flown = np.minimum(np.arange(1, H + 1)[None, None, :, None], plan_slots[:, :, None, :])  # [E, K, H, N] by h
    step_m = sc.uav_speed_max_mps * sc.slot_s
    pos = np.clip(uav[:, None, None] + a[:, :, None] * step_m * flown[..., None], 0.0, sc.area_m)  # [E,K,H,N,2]
    u = np.broadcast_to(users[:, None], (E, K) + users.shape[1:])
    _, rate, _ = ph.serve(pos.reshape(-1, N, 2), u.reshape(-1, sc.num_users, 2), sc)
    rate_part = ph.rate_reward(rate, sc).mean(axis=1).reshape(E, K, H).sum(axis=2)
    e_flight = ph.flight_energy_j(np.hypot(a[..., 0], a[..., 1]) * step_m, sc)  # [E, K, N] per slot flown
    return rate_part - (e_flight / sc.energy_max_j * np.minimum(plan_slots, H)).mean(axis=2)


def planner_returns(sc: Scenario, first: int, worlds: int, horizon: int, rounds: int = 2) -> np.ndarray:
    env = UavMecEnv(sc, worlds, seed=EVAL_SEED)
    obs = env.reset(env_seeds=episode_seeds(EVAL_SEED, first, worlds))
    menu = plans()
    total = np.zeros(worlds)
    for t in range(sc.episode_slots):
        act = nearest_policy(obs, sc, np.random.default_rng(0)).astype(np.float64)
        slots = np.ones((worlds, sc.num_uavs))  # nearest's action is a one-slot plan
        H = min(horizon, sc.episode_slots - t)
        users = np.empty((worlds, H, sc.num_users, 2))
        u = np.array(env.user_xy)
        for h in range(H):  # the users' known future positions
            u = ph.move_users(u, env._user_step[:, t + h], sc.area_m)
            users[:, h] = u
        for _ in range(rounds):
            for n in range(sc.num_uavs):
                best = plan_values(env, act, slots, n, users, menu, sc).argmax(axis=1)
                act[:, n] = menu[0][best]
                slots[:, n] = menu[1][best]
        obs, reward, _, _ = env.step(shield_actions(np.array(env.uav_xy), act, sc).astype(np.float32))
        total += reward.mean(axis=1)
    return total


def nearest_returns(sc: Scenario, first: int, worlds: int, every: int = 25
                    ) -> tuple[np.ndarray, list[float], list[float]]:
    """`nearest`'s returns and, every `every` slots, its slot reward and the placement search's."""
    env = UavMecEnv(sc, worlds, seed=EVAL_SEED)
    obs = env.reset(env_seeds=episode_seeds(EVAL_SEED, first, worlds))
    grid_1d = np.linspace(0.0, sc.area_m, int(sc.area_m / 5.0) + 1)
    grid = np.stack(np.meshgrid(grid_1d, grid_1d), axis=-1).reshape(-1, 2)
    G, N = len(grid), sc.num_uavs
    total, at, placed = np.zeros(worlds), [], []
    ob = np.asarray(sc.obstacles, dtype=np.float64).reshape(-1, 3)
    in_zone = np.any((grid[:, None, 0] - ob[:, 0]) ** 2 + (grid[:, None, 1] - ob[:, 1]) ** 2
                     < (ob[:, 2] + sc.phi_m) ** 2, axis=1)  # [G] grid points inside a safe zone (6e)
    rng = np.random.default_rng(0)
    for t in range(sc.episode_slots):  # `nearest` as `pfdrl evaluate --policy nearest` runs it (no shield)
        obs, reward, _, info = env.step(nearest_policy(obs, sc, rng).astype(np.float32))
        total += reward.mean(axis=1)
        if t % every != every - 1:
            continue
        users = np.array(env.user_xy)
        at.append(float(ph.rate_reward(info["rate_bps"], sc).mean()))
        pos = np.array(env.uav_xy)
        for _ in range(3):
            for n in range(N):
                p = np.repeat(pos[:, None], G + 1, axis=1)  # candidate G: stay where it is
                p[:, :G, n] = grid[None]
                p = p.reshape(-1, N, 2)
                r = ph.rate_reward(ph.serve(p, np.repeat(users, G + 1, axis=0), sc)[1], sc).mean(axis=1)
                bad = ph.too_close(p, sc.psi_m).any(axis=1).reshape(worlds, G + 1)
                bad[:, :G] |= in_zone[None]
                r = np.where(bad, -np.inf, r.reshape(worlds, G + 1))
                r[:, G] = np.maximum(r[:, G], -1e9)  # staying is always allowed
                pos[:, n] = p.reshape(worlds, G + 1, N, 2)[np.arange(worlds), r.argmax(axis=1), n]
        placed.append(float(ph.rate_reward(ph.serve(pos, users, sc)[1], sc).mean()))
    return total, at, placed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-45")
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--first", type=int, default=0, help="the first world's episode number (to split a run)")
    ap.add_argument("--horizon", type=int, default=20)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    t0 = time.perf_counter()
    near, at, placed = nearest_returns(sc, args.first, args.worlds)
    last = args.first + args.worlds - 1
    print(f"{args.scenario}, worlds {args.first}..{last} of `pfdrl evaluate --seed {EVAL_SEED}`")
    print(f"nearest                         : mean return {near.mean():7.2f}  per world {np.round(near, 1).tolist()}")
    T = sc.episode_slots
    print(f"placement search, sampled slots : slot reward {np.mean(placed):.4f} against nearest's {np.mean(at):.4f} "
          f"(x {T}: {T * np.mean(placed):.1f} against {T * np.mean(at):.1f})")
    plan = planner_returns(sc, args.first, args.worlds, args.horizon)
    print(f"planner (horizon {args.horizon:3d})           : mean return {plan.mean():7.2f}  per world "
          f"{np.round(plan, 1).tolist()}  ({plan.mean() - near.mean():+.2f} over nearest)")
    print(f"wall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
