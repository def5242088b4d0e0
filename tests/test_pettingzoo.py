"""The PettingZoo adapter passes the official parallel API test."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test  # noqa: E402

from pfdrl_cli.sim.pettingzoo import parallel_env  # noqa: E402


def test_parallel_api_test_passes():
    parallel_api_test(parallel_env("paper-30", seed=0), num_cycles=250)


def test_state_and_truncation():
    env = parallel_env("smoke", seed=1)
    obs, _ = env.reset(seed=3)
    assert env.state().shape == (env.scenario.state_dim,)
    np.testing.assert_array_equal(obs["uav_0"][:2], env.state()[:2])
    for _ in range(env.scenario.episode_slots):
        _, rew, term, trunc, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert all(trunc.values()) and not any(term.values())
    assert env.agents == []
