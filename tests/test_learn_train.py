"""A short PF-MADDPG training run on the `smoke` scenario learns: greedy return improves over
the initial policy and beats the `random` baseline (deterministic on CPU for a fixed seed)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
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
    before = torch.get_num_threads()  # at most 2 threads here, and the process's count restored after
    torch.set_num_threads(min(2, before))
    try:
        _learns_on_smoke()
    finally:
        torch.set_num_threads(before)


def _learns_on_smoke() -> None:
    cfg = LearnerConfig.from_preset("smoke", algo="pf-maddpg")
    env = UavMecEnv(SC, num_envs=4, seed=0)
    learner = StackedMaddpg(cfg, env.obs_index, env.state_dim, seeds=[0])
    initial = greedy_return(lambda o, r: greedy_policy(learner)(o, 0))
    random = greedy_return(lambda o, r: POLICIES["random"](o, SC, r))
    rng, steps, metrics = np.random.default_rng(1), 0, []
    for episode in range(100):
        obs, truncated = env.reset(), np.zeros(1, dtype=bool)
        while not truncated[0]:
            state, hover = env.state(), env.hover_reward()  # the default shaping's potential at s
            action = learner.act(obs[None], cfg.noise_std(episode), rng, uniform=learner.warming_up(steps))[0]
            obs, reward, truncated, info = env.step(action)
            steps += 1
            learner.observe(state[None], action[None], reward[None], env.state()[None], info["terminated"][None],
                            hover=hover[None], next_hover=env.hover_reward()[None])
            m = learner.maybe_update(steps)
            if m is not None:
                metrics.append(m)
    final = greedy_return(lambda o, r: greedy_policy(learner)(o, 0))
    assert learner.check_finite() is None
    assert len(metrics) > 100 and all(np.isfinite(m["critic_loss"].value).all() for m in metrics)
    assert final > initial + 5.0, (initial, final)
    assert final > random + 5.0, (random, final)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["maddpg", "f-maddpg", "pf-maddpg"])
def test_trained_critics_predict_the_return_the_greedy_policy_earns(algo: str, tmp_path) -> None:
    """Q_n(s_t, pi(o_t)) against the discounted return G_t actually earned (TD3's overestimation
    check). Critics trained on shielded actions, or mixed from unrelated inits, missed by 3-190x
    at paper-45 (docs/learners.md); right ones are within a few percent there."""
    from safetensors.torch import load_file

    from pfdrl_cli.cli import main
    from pfdrl_cli.sim.shield import shield_actions

    out = tmp_path / "run"
    # 300 episodes: ratios 1.006 (maddpg), 0.996 (f-maddpg), 0.930 (pf-maddpg) measured at 64fec6c
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--algo", algo, "--episodes", "300",
                 "--checkpoint-every", "0", "--record", "summary", "--out", str(out)]) == 0
    learner = StackedMaddpg.from_state_dict(load_file(out / "resume.safetensors"))
    long = load_scenario("smoke", episode_slots=120)  # G_t for t < 20 then sees ~100 slots (0.95^100 ~ 0.006)
    env = UavMecEnv(long, num_envs=16)
    obs = env.reset(np.arange(5000, 5016))
    states, actions, rewards, hovers = [], [], [], []
    for _ in range(long.episode_slots):
        states.append(env.state())
        hovers.append(env.hover_reward())
        a = learner.act(obs[None])[0]
        actions.append(a)
        obs, r, _, _ = env.step(shield_actions(env.uav_xy, a, long))
        rewards.append(r)
    g, acc = np.zeros((20, 16, SC.num_uavs)), np.zeros((16, SC.num_uavs))
    for t in range(long.episode_slots - 1, -1, -1):
        acc = rewards[t] + learner.config.gamma * acc
        if t < 20:
            g[t] = acc
    s = np.array(states[:20]).reshape(1, -1, learner.state_dim)
    a = np.array(actions[:20]).reshape(1, -1, SC.num_uavs, 2)
    q = learner.critic_values(s, a)[0].reshape(20, 16, SC.num_uavs)  # [t, E, N]
    if learner.config.shaping == "hover":  # the critic learns Q - Phi(s) (potential-based shaping)
        q = q + np.array(hovers[:20]) / (1.0 - learner.config.gamma)
    ratio = float(q.mean() / g.mean())
    assert 0.75 < ratio < 1.3, (algo, float(q.mean()), float(g.mean()))
