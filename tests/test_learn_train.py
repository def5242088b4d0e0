"""A short PF-MADDPG training run on the `smoke` scenario learns: greedy return improves over
the initial policy and beats the `random` baseline (deterministic on CPU for a fixed seed)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from pfdrl_cli.learn import LearnerConfig, StackedMaddpg, greedy_policy
from pfdrl_cli.sim import POLICIES, UavMecEnv, load_scenario

SC = load_scenario("smoke")
EVAL_SEEDS = np.arange(1000, 1016)


def greedy_return(policy: Callable[[np.ndarray, np.random.Generator], np.ndarray]) -> float:
    """Mean over agents and 16 fixed episodes of the undiscounted return."""
    env = UavMecEnv(SC, len(EVAL_SEEDS))
    obs, total, rng = env.reset(EVAL_SEEDS), np.zeros(len(EVAL_SEEDS)), np.random.default_rng(0)
    for _ in range(SC.episode_slots):
        obs, reward, _, _ = env.step(policy(obs, rng))
        total += reward.mean(1)
    return float(total.mean())


def test_pf_maddpg_learns_on_smoke() -> None:
    torch.set_num_threads(min(2, torch.get_num_threads()))
    cfg = LearnerConfig.from_preset("smoke", algo="pf-maddpg")
    env = UavMecEnv(SC, num_envs=4, seed=0)
    learner = StackedMaddpg(cfg, env.obs_index, env.state_dim, seeds=[0])
    initial = greedy_return(lambda o, r: greedy_policy(learner)(o))
    random = greedy_return(lambda o, r: POLICIES["random"](o, SC, r))
    rng, steps, metrics = np.random.default_rng(1), 0, []
    for episode in range(100):
        obs, done = env.reset(), np.zeros(1, dtype=bool)
        while not done[0]:
            state = env.state()
            action = learner.act(obs[None], cfg.noise_std(episode), rng, uniform=learner.warming_up(steps))[0]
            obs, reward, done, info = env.step(action)
            steps += 1
            learner.observe(state[None], action[None], reward[None], env.state()[None], info["terminated"][None])
            m = learner.maybe_update(steps)
            if m is not None:
                metrics.append(m)
    final = greedy_return(lambda o, r: greedy_policy(learner)(o))
    assert learner.check_finite() is None
    assert len(metrics) > 100 and all(np.isfinite(m["critic_loss"]).all() for m in metrics)
    assert final > initial + 5.0, (initial, final)
    assert final > random + 5.0, (random, final)
