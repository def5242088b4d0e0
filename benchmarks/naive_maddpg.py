"""The common public MADDPG structure (starry-sky6688/MADDPG, many tutorials), as a baseline.

Separate nn.Modules and one Adam per network per agent, a Python loop over agents in every
update, per-agent observations stored in the buffer. Same sizes and hyperparameters as
`pfdrl_cli.learn.StackedMaddpg` (64-64 ReLU, tanh actor, batch 256, clip 0.5, tau 0.01), and
the same actor-update variant (other agents' actions from the buffer). Only for benchmarks.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ReLU()]
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class Agent:
    def __init__(self, obs_dim: int, critic_in: int, hidden: tuple[int, ...], lr_actor: float, lr_critic: float):
        self.actor, self.critic = mlp(obs_dim, 2, hidden), mlp(critic_in, 1, hidden)
        self.actor_target, self.critic_target = mlp(obs_dim, 2, hidden), mlp(critic_in, 1, hidden)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=lr_actor)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=lr_critic)

    def pi(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        return torch.tanh((self.actor_target if target else self.actor)(obs))


class NaiveMaddpg:
    """Per-agent loop MADDPG; buffer holds o_n, a_n, r_n, o'_n per agent plus s, s'."""

    def __init__(self, num_agents: int, obs_dim: int, state_dim: int, hidden: tuple[int, ...] = (64, 64),
                 lr_actor: float = 1e-4, lr_critic: float = 1e-3, gamma: float = 0.95, tau: float = 0.01,
                 batch_size: int = 256, capacity: int = 100_000, grad_clip: float = 0.5, seed: int = 0):
        torch.manual_seed(seed)
        self.N, self.gamma, self.tau, self.B, self.clip = num_agents, gamma, tau, batch_size, grad_clip
        self.agents = [Agent(obs_dim, state_dim + 2 * num_agents, hidden, lr_actor, lr_critic)
                       for _ in range(num_agents)]
        self.C, self.size, self.ptr = capacity, 0, 0
        self.o = torch.zeros(num_agents, capacity, obs_dim)
        self.o2 = torch.zeros(num_agents, capacity, obs_dim)
        self.a = torch.zeros(num_agents, capacity, 2)
        self.r = torch.zeros(num_agents, capacity)
        self.s = torch.zeros(capacity, state_dim)
        self.s2 = torch.zeros(capacity, state_dim)
        self.gen = torch.Generator().manual_seed(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs [E, N, obs_dim] -> [E, N, 2]; a loop over agents, as in the public code."""
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)
            return torch.stack([ag.pi(o[:, n]) for n, ag in enumerate(self.agents)], 1).numpy()

    def observe(self, obs: np.ndarray, state: np.ndarray, action: np.ndarray, reward: np.ndarray,
                next_obs: np.ndarray, next_state: np.ndarray) -> None:
        E = state.shape[0]
        pos = (self.ptr + torch.arange(E)) % self.C
        self.o[:, pos] = torch.as_tensor(obs, dtype=torch.float32).transpose(0, 1)
        self.o2[:, pos] = torch.as_tensor(next_obs, dtype=torch.float32).transpose(0, 1)
        self.a[:, pos] = torch.as_tensor(action, dtype=torch.float32).transpose(0, 1)
        self.r[:, pos] = torch.as_tensor(reward, dtype=torch.float32).T
        self.s[pos] = torch.as_tensor(state, dtype=torch.float32)
        self.s2[pos] = torch.as_tensor(next_state, dtype=torch.float32)
        self.ptr, self.size = (self.ptr + E) % self.C, min(self.size + E, self.C)

    def update(self) -> None:
        idx = torch.randint(0, self.size, (self.B,), generator=self.gen)
        o, o2, a, r = self.o[:, idx], self.o2[:, idx], self.a[:, idx], self.r[:, idx]
        s, s2 = self.s[idx], self.s2[idx]
        with torch.no_grad():
            a2 = torch.cat([ag.pi(o2[j], target=True) for j, ag in enumerate(self.agents)], 1)
        a_all = a.transpose(0, 1).reshape(self.B, -1)
        for n, ag in enumerate(self.agents):
            with torch.no_grad():
                y = r[n] + self.gamma * ag.critic_target(torch.cat([s2, a2], 1)).squeeze(1)
            q = ag.critic(torch.cat([s, a_all], 1)).squeeze(1)
            critic_loss = (y - q).pow(2).mean()
            ag.critic_optim.zero_grad()
            critic_loss.backward()
            nn.utils.clip_grad_norm_(ag.critic.parameters(), self.clip)
            ag.critic_optim.step()
            acts = [a[j] for j in range(self.N)]
            acts[n] = ag.pi(o[n])
            actor_loss = -ag.critic(torch.cat([s, *acts], 1)).mean()
            ag.actor_optim.zero_grad()
            actor_loss.backward()
            nn.utils.clip_grad_norm_(ag.actor.parameters(), self.clip)
            ag.actor_optim.step()
        with torch.no_grad():
            for ag in self.agents:
                for net, tgt in ((ag.actor, ag.actor_target), (ag.critic, ag.critic_target)):
                    for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                        pt.mul_(1 - self.tau).add_(p, alpha=self.tau)
