"""The PettingZoo adapter: PettingZoo's own tests, and what MARL libraries expect of an env."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import max_cycles_test, parallel_api_test, parallel_seed_test  # noqa: E402

import pfdrl_cli.sim.pettingzoo as pz  # noqa: E402
from pfdrl_cli.errors import UsageError  # noqa: E402
from pfdrl_cli.sim import UavMecEnv, load_scenario  # noqa: E402
from pfdrl_cli.sim.pettingzoo import parallel_env  # noqa: E402


def _zero(env) -> dict[str, np.ndarray]:
    return {a: np.zeros(2, np.float32) for a in env.agents}


def test_parallel_api_test_passes():
    parallel_api_test(parallel_env("paper-30", seed=0), num_cycles=250)


def test_pettingzoo_seed_and_max_cycles_tests_pass():
    # (PettingZoo's render_test needs a "human" mode, which prints: library code here never does)
    parallel_seed_test(lambda: parallel_env("smoke"), num_cycles=30)
    max_cycles_test(pz)  # parallel_env(max_cycles=4) and env(max_cycles=4)


def test_state_and_truncation():
    env = parallel_env("smoke", seed=1)
    obs, _ = env.reset(seed=3)
    assert env.state().shape == (env.scenario.state_dim,)
    np.testing.assert_array_equal(obs["uav_0"][:2], env.state()[:2])
    for _ in range(env.scenario.episode_slots):
        _, rew, term, trunc, _ = env.step(_zero(env))
    assert all(trunc.values()) and not any(term.values())
    assert env.agents == []


def test_spaces_are_float32_dicts_and_hold_what_the_env_returns():
    env = parallel_env("smoke", seed=1)
    assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
    for a in env.possible_agents:
        assert env.observation_spaces[a] is env.observation_space(a)
        assert env.action_spaces[a] is env.action_space(a)
        assert env.observation_space(a).dtype == env.action_space(a).dtype == np.float32
    assert env.state_space.dtype == np.float32
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(env.scenario.episode_slots):  # the UAVs fly into the corners and edges too
        for a, o in obs.items():
            assert o.dtype == np.float32 and env.observation_space(a).contains(o), a
        assert env.state().dtype == np.float32 and env.state_space.contains(env.state())
        obs, *_ = env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})


def test_reset_infos_have_the_step_infos_keys_and_types():
    env = parallel_env("smoke", seed=1)
    _, reset_infos = env.reset()
    *_, step_infos = env.step(_zero(env))
    assert set(reset_infos) == set(step_infos) == set(env.possible_agents)
    for a in env.possible_agents:
        assert reset_infos[a].keys() == step_infos[a].keys() == {"rate_bps", "violations", "slot"}
        assert [type(v) for v in reset_infos[a].values()] == [type(v) for v in step_infos[a].values()]
        assert reset_infos[a] == {"rate_bps": 0.0, "violations": 0, "slot": 0}  # before the first slot
        assert step_infos[a]["slot"] == 1
    assert sum(i["rate_bps"] for i in step_infos.values()) > 0


def test_an_explicit_seed_gives_exactly_the_run_seed_s_worlds():
    sc = load_scenario("smoke")
    ref = UavMecEnv(sc, 1, seed=7)
    env = parallel_env("smoke", seed=7)
    for _ in range(3):  # episode after episode, the worlds of UavMecEnv(sc, 1, seed=7).reset()
        want = ref.reset()[0].astype(np.float32)
        got, _ = env.reset()
        np.testing.assert_array_equal(np.stack([got[a] for a in env.possible_agents]), want)
        assert env.env_seed == int(ref.env_seeds[0])
    again, _ = env.reset(seed=7)  # reset(seed=7) starts the stream over
    np.testing.assert_array_equal(again["uav_1"], UavMecEnv(sc, 1, seed=7).reset()[0, 1].astype(np.float32))


def test_unseeded_envs_and_their_copies_draw_different_worlds():
    """An unseeded env draws each episode from fresh entropy: two envs, a deepcopy and a pickled
    copy (as SuperSuit's vector envs make them) all start different episodes."""
    a = parallel_env("smoke")
    b, c, d = parallel_env("smoke"), copy.deepcopy(a), pickle.loads(pickle.dumps(a))
    starts = [env.reset()[0]["uav_0"] for env in (a, b, c, d)]
    seeds = {env.env_seed for env in (a, b, c, d)}
    assert len(seeds) == 4
    assert all(not np.array_equal(starts[0], s) for s in starts[1:])
    # and the world is re-creatable from the reported episode seed
    sc = a.scenario
    np.testing.assert_array_equal(UavMecEnv(sc, 1).reset(env_seeds=[a.env_seed])[0, 0].astype(np.float32), starts[0])
    # seeding any copy makes it exact again
    s1, s2 = (env.reset(seed=11)[0]["uav_0"] for env in (c, d))
    np.testing.assert_array_equal(s1, s2)


def test_max_cycles_is_episode_slots():
    env = parallel_env("smoke", max_cycles=5, seed=0)
    assert env.scenario.episode_slots == 5
    env.reset()
    for _ in range(5):
        *_, trunc, _ = env.step(_zero(env))
    assert all(trunc.values()) and env.agents == []
    assert parallel_env("smoke", max_cycles=5, episode_slots=5).scenario.episode_slots == 5
    with pytest.raises(UsageError, match="max_cycles .* and episode_slots .* differ"):
        parallel_env("smoke", max_cycles=5, episode_slots=6)
    # a Scenario object takes the same keys (validated like a scenario file)
    sc = load_scenario("smoke")
    assert parallel_env(sc, max_cycles=9, num_users=8).scenario.num_users == 8
    with pytest.raises(UsageError, match="episode_slots"):
        parallel_env(sc, max_cycles=0)


def test_render_mode_is_a_keyword_and_an_attribute():
    assert parallel_env("smoke").render_mode is None and parallel_env("smoke").render() is None
    env = parallel_env("smoke", seed=0, render_mode="ansi")
    assert env.render_mode == "ansi" and env.metadata["render_modes"] == ["ansi"]
    env.reset()
    env.step(_zero(env))
    text = env.render()
    assert isinstance(text, str) and text.startswith("smoke: slot 1/20")
    assert len(text.splitlines()) == 1 + env.scenario.num_uavs and "uav_1: (" in text
    with pytest.raises(UsageError, match="render_mode must be None or one of ansi"):
        parallel_env("smoke", render_mode="human")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_action_is_refused_and_changes_nothing(bad):
    env = parallel_env("smoke", seed=0)
    env.reset()
    before = env.state().copy()
    with pytest.raises(ValueError, match="action for uav_1 is not finite"):
        env.step({"uav_0": np.zeros(2, np.float32), "uav_1": np.array([0.5, bad], np.float32)})
    np.testing.assert_array_equal(env.state(), before)
    obs, *_ = env.step(_zero(env))  # the episode goes on from where it was
    assert all(np.isfinite(o).all() for o in obs.values())
    with pytest.raises(ValueError, match="must have 2 values"):
        env.step({"uav_0": np.zeros(3, np.float32)})


def test_a_time_aware_policy_driven_by_infos_slot_earns_what_pfdrl_evaluate_logs(tmp_path):
    """infos["slot"] is the t a `time_input slot` actor takes: world 0 of the standard worlds played
    through the adapter with greedy_policy(obs, slot) earns the run's logged evaluation, per UAV."""
    from pfdrl_cli.cli import main
    from pfdrl_cli.learn.maddpg import greedy_policy
    from pfdrl_cli.record import open_log
    from pfdrl_cli.rollout import EVAL_SEED

    run = tmp_path / "run"  # shield off: the adapter applies the actions as given, so must the rollout
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "6", "--eval-every", "6",
                 "--eval-worlds", "1", "--time-input", "slot", "--shield", "off", "--record", "summary",
                 "--out", str(run)]) == 0
    log = open_log(run)
    logged = next(e for e in log.evaluations() if e["trained_episodes"] == 6)
    import torch

    arrays, _ = log.load_checkpoint("ep6")
    policy = greedy_policy({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()})
    env = parallel_env("smoke", seed=EVAL_SEED)  # the stream of run seed EVAL_SEED: world 0 first
    obs, infos = env.reset()
    total = np.zeros(env.scenario.num_uavs)
    slots = []
    while env.agents:
        t = infos["uav_0"]["slot"]
        slots.append(t)
        act = policy(np.stack([obs[a] for a in env.possible_agents])[None], t)[0]
        obs, rewards, _, _, infos = env.step({a: act[n] for n, a in enumerate(env.possible_agents)})
        total += [rewards[a] for a in env.possible_agents]
    assert slots == list(range(env.scenario.episode_slots))
    assert all(i["slot"] == env.scenario.episode_slots for i in infos.values())  # the final observations
    np.testing.assert_allclose(total, logged["return"], rtol=1e-12)
    wrong = policy(np.stack([obs[a] for a in env.possible_agents])[None], 0)  # the slot changes the action
    assert not np.array_equal(wrong, policy(np.stack([obs[a] for a in env.possible_agents])[None], 15))
