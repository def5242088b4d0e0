"""Are a trained run's critics right? Q_n(s, pi(o)) against the discounted return actually earned.

    python benchmarks/value_probe.py RUN_DIR [RUN_DIR...] [--envs 16] [--horizon 100]

For each run (its `resume.safetensors`, i.e. the last checkpoint), rolls the greedy policy out
(shielded when the run trained with the shield) on fresh worlds and, at every slot t of the
first `--horizon` slots, compares critic n's estimate Q_n(s_t, pi(o_t)) with the Monte-Carlo
value G_t = sum_k gamma^k r_{n, t+k} of the rest of the 200-slot episode. With gamma = 0.95 the
cut at slot 200 changes G_t by < gamma^100 ~ 0.6% for t <= 100. The ratio Q / G is the
overestimation measure of Fujimoto et al. 2018 (TD3, Fig. 1). Also prints Q and the eq 9 target
on the run's own replay buffer (the fit the critic is trained for). docs/learners.md has the
numbers that made the buffer hold the actor's (unshielded) action.

A run trained with `--shaping hover` learns Q'(s, a) = Q(s, a) - Phi(s) (potential-based
shaping, Phi(s) = hover_reward(s) times `LearnerConfig.shaping_scale()`, 1 / (1 - gamma) by
default); the probe adds Phi(s_t) back before comparing
with G_t of eq 7's reward (the buffer columns stay in the shaped units the critic is fit to).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from pfdrl_cli.learn import StackedMaddpg
from pfdrl_cli.record import open_log
from pfdrl_cli.sim import UavMecEnv
from pfdrl_cli.sim.shield import shield_actions


def probe(run_dir: Path, envs: int, horizon: int) -> dict[str, float]:
    learner = StackedMaddpg.from_state_dict(load_file(run_dir / "resume.safetensors"))
    sc = open_log(run_dir).scenario
    cfg, N = learner.config, learner.N
    env = UavMecEnv(sc, num_envs=envs, seed=0)
    obs = env.reset(env_seeds=np.arange(2_000_000, 2_000_000 + envs))
    states, actions, rewards, phi = [], [], [], []
    for t in range(sc.episode_slots):
        states.append(env.state())
        phi.append(env.hover_reward() * cfg.shaping_scale() if cfg.shaping == "hover" else np.zeros((envs, N)))
        a = learner.act(obs[None], slot=t)[0]
        actions.append(a)
        executed = shield_actions(env.uav_xy, a, sc) if cfg.shield == "map" else a
        obs, r, _, _ = env.step(executed)
        rewards.append(r)
    r = np.array(rewards)  # [T, E, N]
    g = np.zeros_like(r)
    acc = np.zeros_like(r[0])
    for t in range(len(r) - 1, -1, -1):  # G_t = r_t + gamma G_{t+1}
        acc = r[t] + cfg.gamma * acc
        g[t] = acc
    s = torch.as_tensor(np.array(states[:horizon]), dtype=torch.float32).reshape(1, -1, learner.state_dim)
    a = torch.as_tensor(np.array(actions[:horizon]), dtype=torch.float32).reshape(1, -1, N, 2)
    with torch.no_grad():
        slot = np.repeat(np.arange(horizon), envs)[None]  # [1, horizon * E]: each state's slot
        q = learner.critic_values(s, a, slot)[0].reshape(horizon, envs, N) + np.array(phi[:horizon])  # [t, E, N]
        idx = learner.buffer.sample_indices(learner.keys, 987_654, 2048)
        x = learner._prepare(learner.buffer.sample(idx))
        q_buf = learner._critic_tail(learner.critic.layers,
                                     learner._critic_pre(learner.critic, x["state"], x["joint_action"]))
    mc = g[:horizon]
    return {"Q(s,pi)": float(q.mean()), "G (MC)": float(mc.mean()), "Q/G": float(q.mean() / mc.mean()),
            "Q buffer": float(q_buf.mean()), "y buffer": float(x["y"].mean()), "return": float(r.sum(0).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--horizon", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{'run':40s} {'Q(s,pi)':>9s} {'G (MC)':>9s} {'Q/G':>6s} {'Q buffer':>9s} {'y buffer':>9s} {'return':>8s}")
    for run in args.runs:
        if not (run / "resume.safetensors").is_file():
            print(f"{run}: no resume.safetensors", file=sys.stderr)
            continue
        p = probe(run, args.envs, args.horizon)
        print(f"{str(run):40s} {p['Q(s,pi)']:9.2f} {p['G (MC)']:9.2f} {p['Q/G']:6.2f} {p['Q buffer']:9.2f} "
              f"{p['y buffer']:9.2f} {p['return']:8.1f}")


if __name__ == "__main__":
    main()
