"""The numpy UAV-MEC simulator (no torch import here). See docs/model.md."""

from pfdrl_cli.sim.baselines import POLICIES
from pfdrl_cli.sim.env import UavMecEnv, draw_episode, spawn_env_seeds
from pfdrl_cli.sim.scenario import Hotspot, Scenario, load_scenario, preset_names, scenario_from_dict

__all__ = [
    "POLICIES",
    "Hotspot",
    "Scenario",
    "UavMecEnv",
    "draw_episode",
    "load_scenario",
    "preset_names",
    "scenario_from_dict",
    "spawn_env_seeds",
]
