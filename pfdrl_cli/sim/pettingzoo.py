"""PettingZoo ParallelEnv adapter (extra `[pettingzoo]`): one UavMecEnv with E = 1.

    from pfdrl_cli.sim.pettingzoo import parallel_env
    env = parallel_env("paper-30", seed=0)          # or max_cycles=50, render_mode="ansi", num_users=45

Agents are "uav_0" ... "uav_{N-1}"; observations are o_n (section III-A-1), float32 in [-1, 1];
actions are (dx, dy), float32 in [-1, 1]^2 (clipped to the unit disc); `state()` is the critics'
global state, float32 in [-1, 1]. The time limit (`episode_slots`, alias `max_cycles`) is reported
as truncation, never termination. `infos[agent]` holds `rate_bps` (R_n(t), eq 3; 0.0 at reset,
before any slot), `violations` (constraints 6b-6e broken in the slot; 0 at reset) and `slot`
(the 0-based slot t the returned observations are for: 0 at reset, t after t steps, so
`episode_slots` with the final, truncated observations, for which no action is asked; what a
time-aware policy such as a `time_input slot` learner's acts on), the same keys at reset and at step.

Seeding: `reset(seed=s)` (or `parallel_env(seed=s)`) starts the episode stream of run seed `s`,
exactly the worlds `UavMecEnv(scenario, 1, seed=s).reset()` draws one after another, and later
`reset()` calls continue that stream. An env that was never given a seed draws every episode's
world from fresh OS entropy at each `reset()`, so copies of it in a vector env (also copies made by
pickling one env) never replay the same episodes. `env.env_seed` is the current episode's own
seed: `UavMecEnv(scenario, 1).reset(env_seeds=[env.env_seed])` re-creates its world.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    from gymnasium import spaces
    from pettingzoo import AECEnv, ParallelEnv
    from pettingzoo.utils.conversions import parallel_to_aec
except ImportError as e:  # pragma: no cover
    raise ImportError("the PettingZoo adapter needs the [pettingzoo] extra: pip install 'pfdrl[pettingzoo]'") from e

from pfdrl_cli.errors import UsageError
from pfdrl_cli.sim.env import UavMecEnv, spawn_env_seeds
from pfdrl_cli.sim.scenario import Scenario, load_scenario, scenario_from_dict

RENDER_MODES = ("ansi",)


class UavMecParallelEnv(ParallelEnv):
    metadata = {"name": "pfdrl_uav_mec_v1", "render_modes": list(RENDER_MODES), "is_parallelizable": True}

    def __init__(self, scenario: Scenario, seed: int | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise UsageError(f"render_mode must be None or one of {', '.join(RENDER_MODES)} (got {render_mode!r})")
        self.scenario = scenario
        self.render_mode = render_mode
        self.possible_agents = [f"uav_{n}" for n in range(scenario.num_uavs)]
        self.agents: list[str] = []
        self._seeded = seed is not None
        self._env = UavMecEnv(scenario, num_envs=1, seed=0 if seed is None else int(seed))
        # one space object per agent: seeding one agent's space (PettingZoo's seed tests do) leaves the others' alone
        self.observation_spaces = {
            a: spaces.Box(-1.0, 1.0, shape=(scenario.obs_dim,), dtype=np.float32) for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.possible_agents}
        self.state_space = spaces.Box(-1.0, 1.0, shape=(scenario.state_dim,), dtype=np.float32)
        self._last_info = self._slot_info(None)

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    @property
    def env_seed(self) -> int:
        """The current episode's own seed (`UavMecEnv.reset(env_seeds=[...])` re-creates its world)."""
        return int(self._env.env_seeds[0])

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        o = obs[0].astype(np.float32)  # [N, obs_dim]; normalised positions stay inside [-1, 1] in float32
        return {a: o[n] for n, a in enumerate(self.possible_agents)}

    def _slot_info(self, info: dict[str, Any] | None) -> dict[str, np.ndarray]:
        """[N] arrays of the last slot (zeros before the first slot of an episode)."""
        N = self.scenario.num_uavs
        if info is None:
            return {"rate_bps": np.zeros(N), "violations": np.zeros(N, np.int64), "users_served": np.zeros(N, np.int64)}
        served = info["served"][0]
        return {"rate_bps": info["rate_bps"][0], "violations": info["violations"][0],
                "users_served": np.bincount(served[served >= 0], minlength=N)}

    def _infos(self) -> dict[str, dict[str, Any]]:
        rate, viol = self._last_info["rate_bps"], self._last_info["violations"]
        slot = int(self._env.t)  # the slot the observations returned with these infos are for
        return {a: {"rate_bps": float(rate[n]), "violations": int(viol[n]), "slot": slot}
                for n, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._seeded = True
            self._env = UavMecEnv(self.scenario, num_envs=1, seed=int(seed))
        if self._seeded:
            obs = self._env.reset()
        else:
            obs = self._env.reset(env_seeds=spawn_env_seeds(np.random.SeedSequence(), 1))  # OS entropy
        self.agents = list(self.possible_agents)
        self._last_info = self._slot_info(None)
        return self._obs_dict(obs), self._infos()

    def step(self, actions: dict[str, np.ndarray]):
        a = np.zeros((1, self.scenario.num_uavs, 2))
        for n, agent in enumerate(self.possible_agents):
            if agent in actions:
                act = np.asarray(actions[agent], dtype=np.float64)
                if act.size != 2:
                    raise ValueError(f"action for {agent} must have 2 values (dx, dy), got shape {act.shape}")
                if not np.isfinite(act).all():
                    # a NaN would propagate into positions and observations outside the declared space
                    raise ValueError(f"action for {agent} is not finite: {act.reshape(2).tolist()}")
                a[0, n] = act.reshape(2)
        obs, r, done, info = self._env.step(a)
        agents = self.possible_agents
        rewards = {ag: float(r[0, n]) for n, ag in enumerate(agents)}
        terminations = {ag: False for ag in agents}
        truncations = {ag: bool(done[0]) for ag in agents}
        self._last_info = self._slot_info(info)
        infos = self._infos()
        observations = self._obs_dict(obs)
        if done[0]:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self._env.state()[0].astype(np.float32)

    def render(self) -> str | None:
        """"ansi": one line for the slot and one per UAV (position, users served, rate); else None.
        The terminal map and the Foxglove scene live in `pfdrl replay` and `--foxglove`."""
        if self.render_mode != "ansi":
            return None
        sc, env, last = self.scenario, self._env, self._last_info
        lines = [f"{sc.name}: slot {env.t}/{sc.episode_slots}, episode seed {self.env_seed}"]
        for n, agent in enumerate(self.possible_agents):
            x, y = env.uav_xy[0, n]
            lines.append(f"  {agent}: ({x:6.1f}, {y:6.1f}) m, serves {int(last['users_served'][n])} users at "
                         f"{last['rate_bps'][n] / 1e6:.3f} Mbit/s, violations {int(last['violations'][n])}")
        return "\n".join(lines)

    def close(self) -> None:
        return None


def _scenario(scenario: str | Scenario, max_cycles: int | None, overrides: dict[str, Any]) -> Scenario:
    if max_cycles is not None:
        if overrides.get("episode_slots") not in (None, max_cycles):
            raise UsageError(f"max_cycles ({max_cycles}) and episode_slots ({overrides['episode_slots']}) differ: "
                             "give one of them")
        overrides = {**overrides, "episode_slots": max_cycles}  # PettingZoo's name for the time limit
    if not isinstance(scenario, Scenario):
        return load_scenario(scenario, **overrides)
    given = {k: v for k, v in overrides.items() if v is not None}
    return scenario_from_dict({**scenario.to_dict(), **given}, source="parallel_env") if given else scenario


def parallel_env(
    scenario: str | Scenario = "paper-30",
    seed: int | None = None,
    render_mode: str | None = None,
    max_cycles: int | None = None,
    **overrides: Any,
) -> UavMecParallelEnv:
    """The ParallelEnv of a preset, TOML path or Scenario; `overrides` are scenario keys
    (`num_users=45`), `max_cycles` is PettingZoo's name for `episode_slots`."""
    return UavMecParallelEnv(_scenario(scenario, max_cycles, overrides), seed=seed, render_mode=render_mode)


def env(**kwargs: Any) -> AECEnv:
    """The same environment as an AECEnv (PettingZoo's turn-based API), via `parallel_to_aec`."""
    return parallel_to_aec(parallel_env(**kwargs))
