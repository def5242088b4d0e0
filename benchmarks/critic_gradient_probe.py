"""Does a trained critic know where to fly? Its action gradient against `nearest`'s direction.

    python benchmarks/critic_gradient_probe.py RUN_DIR [RUN_DIR...] [--envs 16]

Rolls `nearest` (shielded) out on 16 fresh paper worlds, takes every 10th slot's state, and for
each UAV n compares dQ_n/da_n at the run's own greedy action pi_n(o_n) with the direction from
pi_n(o_n) to `nearest`'s action (cosine; 0 = the critic's gradient says nothing about where the
users are). Also prints Q_n at the actor's, `nearest`'s and the hover action on those states.
docs/learners.md ("Does a trained policy beat the baselines?") has the numbers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from pfdrl_cli.learn import StackedMaddpg, nets
from pfdrl_cli.record import open_log
from pfdrl_cli.sim import UavMecEnv
from pfdrl_cli.sim.baselines import nearest_policy
from pfdrl_cli.sim.shield import shield_actions


def probe(run_dir: Path, envs: int) -> dict[str, float]:
    learner = StackedMaddpg.from_state_dict(load_file(run_dir / "resume.safetensors"))
    sc = open_log(run_dir).scenario
    N = learner.N
    env = UavMecEnv(sc, num_envs=envs, seed=0)
    obs = env.reset(env_seeds=np.arange(1_000_000, 1_000_000 + envs))
    rng = np.random.default_rng(0)
    states, targets = [], []
    for t in range(sc.episode_slots):
        a = shield_actions(env.uav_xy, nearest_policy(obs, sc, rng), sc)
        if t % 10 == 5:
            states.append(env.state())
            targets.append(a)
        obs, _, _, _ = env.step(a)
    s = torch.as_tensor(np.concatenate(states), dtype=torch.float32)[None]  # [1, B, S]
    a_near = torch.as_tensor(np.concatenate(targets), dtype=torch.float32)  # [B, N, 2]
    B = s.shape[1]
    slot = torch.as_tensor([t for t in range(sc.episode_slots) if t % 10 == 5], dtype=torch.float32)
    slot = slot.repeat_interleave(envs)[None]  # [1, B]: each state's slot (read with time_input slot)
    o = learner._obs(s, slot=slot)  # [N, B, obs]
    state_g = o if learner.ego else learner._critic_state(s, slot)
    with torch.no_grad():
        pi = torch.tanh(nets.forward(learner.actor.layers, o))  # [N, B, 2]

    def q(joint: torch.Tensor) -> torch.Tensor:  # joint [N, B, 2N] -> Q [N, B]
        return learner._critic_tail(learner.critic.layers, learner._critic_pre(learner.critic, state_g, joint))

    joint = learner._joint(pi.transpose(0, 1)[None]).clone().requires_grad_(True)  # [N, B, 2N]
    q_pi = q(joint)
    grad = torch.autograd.grad(q_pi.sum(), joint)[0].view(N, B, N, 2)
    # dQ_n / da_n [N, B, 2]: a_n is block n of the joint action (raw) or block 0 (ego, own first)
    own = torch.stack([grad[n, :, 0 if learner.ego else n] for n in range(N)])
    towards = a_near.transpose(0, 1) - pi
    cos = (own * towards).sum(-1) / (own.norm(dim=-1) * towards.norm(dim=-1) + 1e-9)
    with torch.no_grad():
        j_near = learner._joint(a_near[None])
        return {"cos": float(cos.mean()), "|dQ/da|": float(own.norm(dim=-1).mean()),
                "Q(pi)": float(q_pi.mean()), "Q(nearest)": float(q(j_near).mean()),
                "Q(hover)": float(q(torch.zeros_like(j_near)).mean()), "|pi|": float(pi.norm(dim=-1).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--envs", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{'run':32s} {'cos':>6s} {'|dQ/da|':>8s} {'Q(pi)':>8s} {'Q(nearest)':>10s} {'Q(hover)':>9s} {'|pi|':>5s}")
    for run in args.runs:
        p = probe(run, args.envs)
        print(f"{str(run):32s} {p['cos']:6.2f} {p['|dQ/da|']:8.3f} {p['Q(pi)']:8.2f} {p['Q(nearest)']:10.2f} "
              f"{p['Q(hover)']:9.2f} {p['|pi|']:5.2f}")


if __name__ == "__main__":
    main()
