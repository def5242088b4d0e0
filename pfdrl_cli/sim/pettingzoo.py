"""PettingZoo ParallelEnv adapter (extra `[pettingzoo]`): one UavMecEnv with E = 1.

    from pfdrl_cli.sim.pettingzoo import parallel_env
    env = parallel_env(scenario="paper-30", seed=0)

Agents are "uav_0" ... "uav_{N-1}"; observations are o_n (section III-A-1) in [-1, 1];
actions are (dx, dy) in [-1, 1]^2 (clipped to the unit disc); `state()` is the critics' global
state. The 200-slot end is reported as truncation, never termination.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError as e:  # pragma: no cover
    raise ImportError("the PettingZoo adapter needs the [pettingzoo] extra: pip install 'pfdrl[pettingzoo]'") from e

from pfdrl_cli.sim.env import UavMecEnv
from pfdrl_cli.sim.scenario import Scenario, load_scenario


class UavMecParallelEnv(ParallelEnv):
    metadata = {"name": "pfdrl_uav_mec_v0", "render_modes": []}

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        self.scenario = scenario
        self.possible_agents = [f"uav_{n}" for n in range(scenario.num_uavs)]
        self.agents: list[str] = []
        self._seed = 0 if seed is None else int(seed)
        self._env = UavMecEnv(scenario, num_envs=1, seed=self._seed)
        obs_box = spaces.Box(-1.0, 1.0, shape=(scenario.obs_dim,), dtype=np.float64)
        act_box = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._obs_spaces = {a: obs_box for a in self.possible_agents}
        self._act_spaces = {a: act_box for a in self.possible_agents}
        self.state_space = spaces.Box(-1.0, 1.0, shape=(scenario.state_dim,), dtype=np.float64)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[0, n].copy() for n, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._env = UavMecEnv(self.scenario, num_envs=1, seed=int(seed))
        obs = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._obs_dict(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        a = np.zeros((1, self.scenario.num_uavs, 2))
        for n, agent in enumerate(self.possible_agents):
            if agent in actions:
                a[0, n] = np.asarray(actions[agent], dtype=np.float64).reshape(2)
        obs, r, done, info = self._env.step(a)
        agents = self.possible_agents
        rewards = {ag: float(r[0, n]) for n, ag in enumerate(agents)}
        terminations = {ag: False for ag in agents}
        truncations = {ag: bool(done[0]) for ag in agents}
        infos = {
            ag: {"rate_bps": float(info["rate_bps"][0, n]), "violations": int(info["violations"][0, n])}
            for n, ag in enumerate(agents)
        }
        observations = self._obs_dict(obs)
        if done[0]:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self._env.state()[0]

    def render(self) -> None:  # text/terminal rendering lives in `pfdrl replay`
        return None

    def close(self) -> None:
        return None


def parallel_env(scenario: str | Scenario = "paper-30", seed: int | None = None, **overrides: Any) -> UavMecParallelEnv:
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, **overrides)
    return UavMecParallelEnv(sc, seed=seed)
