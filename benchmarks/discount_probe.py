"""What moving is worth to a learner with discount gamma: hover against nearest, per slot.

    python benchmarks/discount_probe.py [--scenario paper-45] [--envs 16]

Rolls out `hover`, `nearest` and `nearest` with its moves scaled down on the same worlds and
prints the undiscounted return and V_gamma(s_0) = sum_t gamma^t r_t of the team reward (eq 7)
for gamma = 0.95, 0.99, 0.995. Training bootstraps through the 200-slot time limit, so the
critic learns the infinite-horizon discounted value: with gamma = 0.95 it sees ~20 slots.
docs/learners.md has the numbers and what they mean for the default gamma.
"""

from __future__ import annotations

import argparse

import numpy as np

from pfdrl_cli.sim import POLICIES, UavMecEnv, load_scenario

GAMMAS = (0.95, 0.99, 0.995)


def rollout(sc, policy: str, scale: float, envs: int, seed: int) -> np.ndarray:
    """Team reward per slot [T, E] (mean over UAVs of eq 7)."""
    env = UavMecEnv(sc, num_envs=envs, seed=seed)
    obs = env.reset()
    rewards = []
    for t in range(sc.episode_slots):
        action = POLICIES[policy](obs, sc, np.random.default_rng(t)) * scale
        obs, r, _, _ = env.step(action.astype(np.float32))
        rewards.append(r.mean(axis=1))
    return np.array(rewards)


def value_at_start(r: np.ndarray, gamma: float) -> np.ndarray:
    """sum_t gamma^t r_t per world [E]."""
    return ((gamma ** np.arange(len(r)))[:, None] * r).sum(axis=0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="paper-45")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seed", type=int, default=12345)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    print(f"{args.scenario}, {args.envs} worlds, team reward per episode")
    print(f"{'policy':15s} {'return':>8s} " + " ".join(f"V(g={g})".rjust(10) for g in GAMMAS))
    for policy, scale in (("hover", 1.0), ("nearest", 1.0), ("nearest", 0.5), ("nearest", 0.25)):
        r = rollout(sc, policy, scale, args.envs, args.seed)
        name = policy if scale == 1.0 else f"{policy} x{scale}"
        print(f"{name:15s} {r.sum(0).mean():8.2f} "
              + " ".join(f"{value_at_start(r, g).mean():10.2f}" for g in GAMMAS))


if __name__ == "__main__":
    main()
