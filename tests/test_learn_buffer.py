"""Replay buffer: ring wrap-around, shapes, obs gathers, counter-based sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pfdrl_cli.learn.buffer import DerivedField, ReplayBuffer, run_keys, splitmix64, splitmix64_ref
from pfdrl_cli.sim import UavMecEnv, load_scenario


def _fill(buf: ReplayBuffer, start: int, E: int) -> None:
    R, S, N = buf.runs, buf.state_dim, buf.num_agents
    v = np.arange(start, start + E, dtype=np.float64)
    r_off = 1000.0 * np.arange(R)[:, None]
    base = (v[None, :] + r_off)  # [R, E]
    buf.add(np.repeat(base[..., None], S, -1), np.repeat(base[..., None, None], N, -2).repeat(2, -1),
            np.repeat(base[..., None], N, -1), np.repeat(base[..., None], S, -1) + 0.5, (base % 2 == 0))


def test_ring_wraps_around_and_keeps_the_newest() -> None:
    buf = ReplayBuffer(runs=2, capacity=5, state_dim=3, num_agents=2)
    _fill(buf, 0, 3)
    assert len(buf) == 3 and buf.ptr == 3
    _fill(buf, 3, 4)  # 7 transitions into 5 slots: 5, 6 overwrite 0, 1
    assert len(buf) == 5 and buf.ptr == 2
    assert buf.data["state"][0, :, 0].tolist() == [5, 6, 2, 3, 4]
    assert buf.data["state"][1, :, 0].tolist() == [1005, 1006, 1002, 1003, 1004]
    assert buf.data["next_state"][0, :, 1].tolist() == [5.5, 6.5, 2.5, 3.5, 4.5]
    assert buf.data["terminated"][0].tolist() == [0, 1, 1, 0, 1]
    assert buf.data["action"].shape == (2, 5, 2, 2) and buf.data["action"].dtype == torch.float32


def test_sample_gathers_the_right_rows_per_run() -> None:
    buf = ReplayBuffer(runs=2, capacity=8, state_dim=3, num_agents=2)
    _fill(buf, 0, 8)
    idx = torch.tensor([[7, 0, 3], [1, 1, 6]])
    b = buf.sample(idx)
    assert b.state[:, :, 0].tolist() == [[7, 0, 3], [1001, 1001, 1006]]
    assert b.action.shape == (2, 3, 2, 2) and b.reward.shape == (2, 3, 2) and b.terminated.shape == (2, 3)
    assert b.reward[1, 2].tolist() == [1006, 1006]


def test_sample_of_some_runs_reads_those_runs_and_keeps_each_passs_batch() -> None:
    buf = ReplayBuffer(runs=3, capacity=8, state_dim=3, num_agents=2)
    _fill(buf, 0, 8)
    idx = torch.tensor([[7, 0, 3], [1, 1, 6], [2, 5, 4]])
    whole = buf.sample(idx)
    want = whole.state.clone()
    first = buf.sample(idx[1:2], first_run=1)  # run 1 alone
    last = buf.sample(idx[1:], first_run=1)  # runs 1-2
    assert first.state[:, :, 0].tolist() == [[1001, 1001, 1006]]
    assert torch.equal(last.state, want[1:]) and torch.equal(last.reward, whole.reward[1:])
    assert torch.equal(first.state, want[1:2])  # not overwritten by the later sample of other runs
    assert torch.equal(whole.state, want)
    with pytest.raises(ValueError, match="not all among"):
        buf.sample(idx[:2], first_run=2)


def test_add_rejects_wrong_shapes() -> None:
    buf = ReplayBuffer(runs=1, capacity=8, state_dim=3, num_agents=2)
    with pytest.raises(ValueError, match="action must have shape"):
        buf.add(np.zeros((1, 2, 3)), np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), np.zeros((1, 2, 3)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="terminated"):
        buf.add(np.zeros((2, 3)), np.zeros((2, 2, 2)), np.zeros((2, 2)), np.zeros((2, 3)), np.zeros(2))


def test_splitmix_matches_the_reference_and_indices_are_in_range() -> None:
    xs = [0, 1, 12345, 2**62 + 7]
    got = splitmix64(torch.tensor(xs, dtype=torch.int64)).tolist()
    assert [g & (2**64 - 1) for g in got] == [splitmix64_ref(x) for x in xs]
    buf = ReplayBuffer(runs=3, capacity=100, state_dim=2, num_agents=1)
    z = np.zeros
    buf.add(z((3, 37, 2)), z((3, 37, 1, 2)), z((3, 37, 1)), z((3, 37, 2)), z((3, 37)))
    keys = run_keys(torch.tensor([1, 2, 1]))
    idx = buf.sample_indices(keys, 4, 5000)
    assert idx.min() >= 0 and idx.max() < 37
    assert torch.equal(idx[0], idx[2]) and not torch.equal(idx[0], idx[1])  # a run's draws depend on its seed only
    counts = torch.bincount(idx[0], minlength=37).float()
    assert counts.std() / counts.mean() < 0.15  # roughly uniform
    assert not torch.equal(buf.sample_indices(keys, 5, 5000), idx)


def test_observations_rebuilt_from_states_equal_the_env_observations() -> None:
    from pfdrl_cli.learn import LearnerConfig, StackedMaddpg
    env = UavMecEnv(load_scenario("smoke"), num_envs=3, seed=4)
    obs = env.reset()
    learner = StackedMaddpg(LearnerConfig.from_preset("smoke", obs_encoding="raw"), env.obs_index, env.state_dim)
    s = torch.as_tensor(env.state(), dtype=torch.float32)[None]  # [1, E, S] (raw: the gather itself)
    got = learner._obs(s).reshape(env.scenario.num_uavs, 3, -1).transpose(0, 1)
    assert torch.equal(got, torch.as_tensor(obs, dtype=torch.float32))


def test_state_dict_round_trip() -> None:
    buf = ReplayBuffer(runs=1, capacity=6, state_dim=3, num_agents=2)
    _fill(buf, 0, 5)
    _fill(buf, 5, 3)
    other = ReplayBuffer(runs=1, capacity=6, state_dim=3, num_agents=2)
    other.load_state_dict(buf.state_dict())
    assert (other.ptr, other.size) == (buf.ptr, buf.size)
    for k in buf.data:
        assert torch.equal(other.data[k], buf.data[k])


def _positions(rng: np.random.Generator, R: int, E: int, N: int, M: int) -> np.ndarray:
    """Global states [R, E, 2N + 2M] on a coarse grid, so exact distance ties are common."""
    return (rng.integers(-4, 5, size=(R, E, 2 * N + 2 * M)) / 4.0).astype(np.float32)


def _add_states(buf: ReplayBuffer, rng: np.random.Generator, E: int) -> None:
    R, N, S = buf.runs, buf.num_agents, buf.state_dim
    M = (S - 2 * N) // 2
    buf.add(_positions(rng, R, E, N, M), np.zeros((R, E, N, 2)), np.zeros((R, E, N)), _positions(rng, R, E, N, M),
            np.zeros((R, E)))


def ego_buffer(R: int, capacity: int, N: int, M: int) -> ReplayBuffer:
    from pfdrl_cli.learn.encoding import buffer_fields

    S = 2 * N + 2 * M
    return ReplayBuffer(runs=R, capacity=capacity, state_dim=S, num_agents=N, derived=buffer_fields("ego", S, N))


def test_derived_fields_are_computed_when_stored_and_sampled_with_their_rows() -> None:
    # a hook of any shape and source: the buffer knows nothing of what it computes
    hook = DerivedField("next_state", (2,), torch.int16, lambda s: 2 * s[..., :2])
    buf = ReplayBuffer(runs=2, capacity=5, state_dim=3, num_agents=2, derived={"pair": hook})
    _fill(buf, 0, 3)
    _fill(buf, 3, 4)  # the ring wraps: positions hold transitions 5, 6, 2, 3, 4 (next_state = v + 0.5)
    assert buf.derived["pair"].dtype == torch.int16 and buf.derived["pair"].shape == (2, 5, 2)
    b = buf.sample(torch.tensor([[0, 4], [2, 2]]))
    assert b.derived["pair"].tolist() == [[[11, 11], [9, 9]], [[2005, 2005], [2005, 2005]]]
    assert ReplayBuffer.bytes_per_transition(3, 2, {"pair": hook}) == ReplayBuffer.bytes_per_transition(3, 2) + 4
    assert ReplayBuffer(1, 1, 3, 2).derived == {} and ReplayBuffer(1, 1, 3, 2).sample(torch.zeros(1, 1)
                                                                                        .long()).derived == {}


def test_stored_user_orders_are_the_ego_sort_of_the_sampled_states() -> None:
    from pfdrl_cli.learn.encoding import ego_from_state, encode, user_order
    from pfdrl_cli.sim import physics as ph

    rng = np.random.default_rng(3)
    R, N, M = 2, 3, 7
    buf = ego_buffer(R, 50, N, M)
    for _ in range(4):  # 80 transitions into 50 slots: the ring wraps
        _add_states(buf, rng, 20)
    assert buf.derived["order"].dtype == torch.uint8 and buf.derived["order"].shape == (R, 50, N, M)
    b = buf.sample(buf.sample_indices(run_keys(torch.arange(R)), 0, 64))
    uav_order = torch.as_tensor([[n] + [j for j in range(N) if j != n] for n in range(N)])
    for state, stored in ((b.state, b.derived["order"]), (b.next_state, b.derived["next_order"])):
        assert stored.shape == (R, 64, N, M)  # [R, B, N, M], like o below
        order = stored.long()
        assert torch.equal(order, user_order(state, N))
        o = state[:, :, torch.as_tensor(ph.observation_index(N, M))]  # [R, B, N, obs_dim]
        want = encode(o, N, "ego")
        assert torch.equal(encode(o, N, "ego", order), want)  # ties included
        # the learner's path: every agent's encoding straight from s, rows r * N + n
        per_agent = order.transpose(1, 2).contiguous()  # [R, N, B, M]: rows r * N + n of the stacked nets
        assert torch.equal(ego_from_state(state, per_agent, uav_order), want.transpose(1, 2).reshape(R * N, 64, -1))
        d2 = (o[..., 2 * N :].unflatten(-1, (M, 2)) - o[..., None, :2]).pow(2).sum(-1)
        assert torch.equal(order, d2.argsort(dim=-1, stable=True))
    assert (b.derived["order"].long() != torch.arange(M)).any()  # not the identity: the sort did something


def test_user_orders_are_recomputed_on_load_and_wide_worlds_use_int16() -> None:
    rng = np.random.default_rng(4)
    R, N, M = 2, 2, 300
    buf = ego_buffer(R, 40, N, M)
    _add_states(buf, rng, 25)
    _add_states(buf, rng, 25)  # 50 into 40 slots: the ring wraps
    assert len(buf) == 40 and buf.ptr == 10
    assert buf.derived["order"].dtype == torch.int16 and int(buf.derived["order"].max()) == M - 1
    for m, dtype in ((256, torch.uint8), (257, torch.int16)):  # uint8 holds indices up to 255
        assert ego_buffer(1, 1, N, m).derived["order"].dtype == dtype
    # the benchmarks' memory formula is the allocation: 4 B per float field (slot included), 2 B per int16 order
    S = 2 * N + 2 * M
    assert ReplayBuffer.bytes_per_transition(S, N, buf.hooks) == 4 * (2 * S + 3 * N + 3) + 2 * 2 * N * M
    assert buf.nbytes == R * 40 * ReplayBuffer.bytes_per_transition(S, N, buf.hooks)
    plain = ReplayBuffer(R, 40, S, N)
    assert plain.nbytes == R * 40 * ReplayBuffer.bytes_per_transition(S, N)
    chunked = ego_buffer(R, 40, N, M)
    chunked.data = {k: v.clone() for k, v in buf.data.items()}
    chunked.size, chunked.ptr = buf.size, buf.ptr
    chunked._recompute_derived(chunk=7)  # chunk boundaries that do not divide the size
    assert all(torch.equal(chunked.derived[k], buf.derived[k]) for k in buf.derived)
    sd = {k: v.clone() for k, v in buf.state_dict().items()}
    assert not any("order" in k for k in sd)  # derived, not checkpointed
    again = ego_buffer(R, 40, N, M)
    again.load_state_dict(sd)
    one = [{k: (v[r : r + 1] if v.ndim else v) for k, v in sd.items()} for r in range(R)]
    runs = ego_buffer(R, 40, N, M)
    runs.load_runs(one)
    for k in ("order", "next_order"):
        assert torch.equal(again.derived[k], buf.derived[k]) and torch.equal(runs.derived[k], buf.derived[k])
