"""What `time_input slot` costs: a gradient step of the default learner with and without t / T.

    python benchmarks/time_input_bench.py [--scenario moving-45] [--runs 5] [--trials 5] [--steps 50]

Both learners are built on the same scenario sizes and filled with the same random transitions
(states, actions, rewards, slots); each timing is the best of `--trials` blocks of `--steps`
update rounds (the machine may be shared). Prints the time per update round of each and their
ratio, measured side by side in one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from pfdrl_cli.learn import LearnerConfig, StackedMaddpg
from pfdrl_cli.sim import UavMecEnv, load_scenario


def build(cfg: LearnerConfig, env: UavMecEnv, runs: int, fill: int, T: int) -> StackedMaddpg:
    learner = StackedMaddpg(cfg, env.obs_index, env.state_dim, seeds=list(range(runs)), episode_slots=T)
    rng = np.random.default_rng(0)
    S, N = env.state_dim, env.scenario.num_uavs
    learner.buffer.add(rng.uniform(-1, 1, (runs, fill, S)), rng.uniform(-1, 1, (runs, fill, N, 2)),
                       rng.normal(size=(runs, fill, N)), rng.uniform(-1, 1, (runs, fill, S)),
                       np.zeros((runs, fill)), None, rng.integers(0, T, (runs, fill)))
    return learner


def per_round_s(learner: StackedMaddpg, steps: int, trials: int) -> float:
    env_steps = learner.config.warmup_steps
    best = float("inf")
    for _ in range(trials):
        t0 = time.perf_counter()
        for _ in range(steps):
            env_steps += learner.config.update_every
            learner.maybe_update(env_steps)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="moving-45")
    ap.add_argument("--runs", type=int, default=5, help="runs stacked in one learner (a compare task's batch)")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--steps", type=int, default=50, help="update rounds per trial")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    env = UavMecEnv(sc, num_envs=1)
    base = dataclasses.replace(LearnerConfig(), buffer_size=20_000)
    fill = base.buffer_size
    print(f"{args.scenario}: N={sc.num_uavs} M={sc.num_users}, {args.runs} runs stacked, "
          f"{base.updates_per_step} gradient steps per round, batch {base.batch_size}, {args.threads} threads, "
          f"load average {os.getloadavg()[0]:.2f}")
    out = {}
    for name in ("none", "slot"):
        learner = build(dataclasses.replace(base, time_input=name), env, args.runs, fill, sc.episode_slots)
        per_round_s(learner, 5, 1)  # warm-up
        out[name] = per_round_s(learner, args.steps, args.trials)
        print(f"time_input {name:4s}: {1e3 * out[name]:8.2f} ms per update round")
    print(f"slot / none: {out['slot'] / out['none']:.3f}")


if __name__ == "__main__":
    main()
