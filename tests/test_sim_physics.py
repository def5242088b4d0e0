"""The system model against hand-computed values (eqs 1-7, constraints 6b-6e)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfdrl_cli.errors import UsageError
from pfdrl_cli.sim import UavMecEnv, load_scenario
from pfdrl_cli.sim import physics as ph


@pytest.fixture
def sc():
    return load_scenario("paper-30")


def test_defaults_are_the_documented_ones(sc):
    assert sc.rho0 == pytest.approx(1e-5)  # -50 dB
    assert sc.noise_w == pytest.approx(1e-13)  # -100 dBm = 1e-10 mW = 1e-13 W
    assert (sc.num_uavs, sc.num_users, sc.area_m, sc.episode_slots) == (4, 30, 200.0, 200)
    assert (sc.uav_speed_max_mps, sc.user_speed_max_mps, sc.phi_m, sc.users_per_uav) == (10.0, 2.0, 10.0, 5)


def test_user_directly_below_has_gain_rho0_over_h2(sc):
    uav = np.array([[[100.0, 100.0]]])
    user = np.array([[[100.0, 100.0], [130.0, 140.0]]])
    d = ph.horizontal_distance(uav, user)
    assert d[0, 0, 0] == 0.0
    assert d[0, 1, 0] == pytest.approx(50.0)  # 30-40-50 triangle, eq 1
    g = ph.channel_gain(d, sc.altitude_m, sc.rho0)
    assert g[0, 0, 0] == pytest.approx(1e-5 / 50.0**2)  # eq 2 at d = 0
    assert g[0, 1, 0] == pytest.approx(1e-5 / (50.0**2 + 50.0**2))


def test_rate_eq3_with_equal_bandwidth_share(sc):
    # two users on UAV 0 (B/2 each), one on UAV 1 (all of B)
    se = np.array([[10.0, 8.0, 6.0, 99.0]])  # [E=1, M=4] on each user's serving UAV
    served = np.array([[0, 0, 1, -1]])  # user 3 unserved: its 99 must not count
    rate, user_rate = ph.uav_rates(served, se, bandwidth_hz=1e6, num_uavs=3)
    assert rate[0, 0] == pytest.approx(0.5e6 * 10 + 0.5e6 * 8)
    assert rate[0, 1] == pytest.approx(1e6 * 6)
    assert rate[0, 2] == 0.0
    np.testing.assert_allclose(user_rate[0], [5e6, 4e6, 6e6, 0.0])
    # SNR of a user below a UAV: P rho0 / (H^2 sigma^2) = 0.1 * 1e-5 / (2500 * 1e-13) = 4000
    assert sc.snr_max == pytest.approx(4000.0)
    assert sc.rate_max_bps == pytest.approx(1e6 * math.log2(4001.0))


def test_energies_eq4_eq5(sc):
    # kappa = 0.5 * 9.65 kg * 1 s; moving 10 m in 1 s -> 0.5 * 9.65 * 100 = 482.5 J
    assert ph.flight_energy_j(np.array([10.0]), sc)[0] == pytest.approx(482.5)
    assert ph.flight_energy_j(np.array([0.0]), sc)[0] == 0.0
    # gamma_c C R f^2 = 1e-28 * 1000 * 1e7 * 1e18 = 1.0 J at 10 Mbit/s
    assert ph.compute_energy_j(np.array([1e7]), sc)[0] == pytest.approx(1.0)
    assert sc.energy_max_j == pytest.approx(482.5 + 1e-7 * sc.rate_max_bps)


def test_reward_eq7_team_mean_minus_own_penalty(sc):
    rate = np.array([[6e6, 3e6, 0.0, 12e6]])
    energy = np.array([[100.0, 0.0, 50.0, 200.0]])
    viol = np.array([[0, 2, 0, 1]])
    r = ph.reward(rate, energy, viol, sc)
    team = np.mean(rate[0] / sc.rate_max_bps - energy[0] / sc.energy_max_j)
    np.testing.assert_allclose(r[0], team - 1.0 * viol[0])
    local = ph.reward(rate, energy, viol, load_scenario("paper-30", reward_sharing="local"))
    np.testing.assert_allclose(local[0], rate[0] / sc.rate_max_bps - energy[0] / sc.energy_max_j - viol[0])


def test_association_capacity_exclusive_nearest_first():
    # 1 env, 3 UAVs in a line, 7 users; capacity 2
    uav = np.array([[[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]]])
    user = np.array([[[1.0, 0], [2.0, 0], [3.0, 0], [99.0, 0], [150.0, 0], [199.0, 0], [250.0, 0]]])
    g = ph.channel_gain(ph.horizontal_distance(uav, user), 50.0, 1e-5)
    served = ph.associate(g, users_per_uav=2)[0]
    counts = np.bincount(served[served >= 0], minlength=3)
    assert counts.max() <= 2 and counts.sum() == 6  # 3 UAVs x 2 slots, one user left out
    # nearest-first: users 0 and 1 take UAV 0, so user 2 (3 m from UAV 0) must go elsewhere
    assert served[0] == 0 and served[1] == 0 and served[2] != 0
    assert served[3] == 1 and served[5] == 2
    assert (served == -1).sum() == 1


def test_boundary_clip_and_violation(sc):
    uav = np.array([[[0.0, 0.0], [200.0, 0.0], [0.0, 200.0], [200.0, 200.0]]])
    a = np.array([[[-1.0, 0.0], [0.0, 0.5], [0.6, 0.8], [1.0, 1.0]]])
    new, flags = ph.move_uavs(uav, a, sc)
    np.testing.assert_allclose(new[0, 0], [0.0, 0.0])  # clipped back into the area
    assert flags[0, 0, ph.C_6C_X_BOUNDARY] and not flags[0, 0, ph.C_6D_Y_BOUNDARY]
    np.testing.assert_allclose(new[0, 1], [200.0, 5.0])
    assert not flags[0, 1].any()
    np.testing.assert_allclose(new[0, 2], [6.0, 200.0])  # y clipped, x moved 6 m
    assert flags[0, 2, ph.C_6D_Y_BOUNDARY]
    # diagonal (1, 1) is clipped to the unit disc: |move| = 10 m, never 14.1 m
    assert flags[0, 3, ph.C_6C_X_BOUNDARY] and flags[0, 3, ph.C_6D_Y_BOUNDARY]


def test_unit_disc_clip_keeps_speed_at_most_vmax():
    a = np.array([[[3.0, 4.0], [0.3, 0.4]]])
    c = ph.clip_unit_disc(a)
    np.testing.assert_allclose(c[0, 0], [0.6, 0.8])
    np.testing.assert_allclose(c[0, 1], [0.3, 0.4])


def test_obstacle_move_refused(sc):
    # obstacle (55, 60, r=10), phi=10: the safe zone is distance < 20 from (55, 60)
    uav = np.array([[[55.0, 85.0], [0.0, 0.0], [200.0, 0.0], [0.0, 200.0]]])
    a = np.array([[[0.0, -1.0], [0, 0], [0, 0], [0, 0]]])  # would go to (55, 75): distance 15 < 20
    new, flags = ph.move_uavs(uav, a, sc)
    np.testing.assert_allclose(new[0, 0], [55.0, 85.0])  # refused: stays
    assert flags[0, 0, ph.C_6E_OBSTACLE]
    a2 = np.array([[[0.0, -0.4], [0, 0], [0, 0], [0, 0]]])  # to (55, 81): distance 21, allowed
    new2, flags2 = ph.move_uavs(uav, a2, sc)
    np.testing.assert_allclose(new2[0, 0], [55.0, 81.0])
    assert not flags2[0, 0].any()


def test_uav_min_distance_violation_counts_both(sc):
    uav = np.array([[[100.0, 10.0], [112.0, 10.0], [0.0, 200.0], [200.0, 200.0]]])
    a = np.array([[[0.3, 0.0], [-0.3, 0.0], [0, 0], [0, 0]]])  # end 6 m apart < psi = 10
    new, flags = ph.move_uavs(uav, a, sc)
    np.testing.assert_allclose(new[0, :2, 0], [103.0, 109.0])  # moves stand (penalty only)
    assert flags[0, 0, ph.C_6B_UAV_DISTANCE] and flags[0, 1, ph.C_6B_UAV_DISTANCE]
    assert not flags[0, 2:].any()


def test_a_free_10_m_move_costs_eq4s_482_5_j_and_hovering_costs_no_flight_energy():
    # eq 4: E^f = 0.5 M t v^2 = 0.5 * 9.65 kg * 1 s * (10 m / 1 s)^2 = 482.5 J
    sc = load_scenario("paper-30")
    uav = np.array([[[100.0, 100.0], [0.0, 0.0], [200.0, 0.0], [0.0, 200.0]]])  # far from obstacles and walls
    new, flags = ph.move_uavs(uav, np.array([[[0.6, 0.8], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]), sc)
    np.testing.assert_allclose(new[0, 0], [106.0, 108.0])  # |a| = 1: the full 10 m of a slot
    assert not flags.any()
    moved = np.hypot(*(new - uav).transpose(2, 0, 1))
    np.testing.assert_allclose(ph.flight_energy_j(moved, sc)[0], [482.5, 0.0, 0.0, 0.0], rtol=1e-12)


def test_step_reward_equals_eq7_recomputed_and_penalty_counted():
    sc = load_scenario("paper-30")
    env = UavMecEnv(sc, num_envs=3, seed=5)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1.5, 1.5, size=(3, 4, 2))
        old = env.uav_xy.copy()
        _, r, _, info = env.step(a)
        # the energies are eqs 4-5 of this slot's own motion and rates, not just any numbers
        moved_m = np.hypot(env.uav_xy[..., 0] - old[..., 0], env.uav_xy[..., 1] - old[..., 1])
        v = moved_m / sc.slot_s
        np.testing.assert_allclose(info["energy_flight_j"], 0.5 * sc.uav_mass_kg * sc.slot_s * v**2)
        np.testing.assert_allclose(info["energy_compute_j"],
                                   sc.gamma_c * sc.cycles_per_bit * info["rate_bps"] * sc.cpu_hz**2)
        energy = info["energy_flight_j"] + info["energy_compute_j"]
        expect = np.mean(info["rate_bps"] / sc.rate_max_bps - energy / sc.energy_max_j, axis=1, keepdims=True)
        np.testing.assert_allclose(r, expect - sc.penalty * info["violations"])
        assert np.array_equal(info["violations"], info["violation_flags"].sum(-1))
        # the served users and rates are the ones at the new positions
        g = ph.channel_gain(ph.horizontal_distance(env.uav_xy, env.user_xy), sc.altitude_m, sc.rho0)
        assert np.array_equal(ph.associate(g, sc.users_per_uav), info["served"])


def test_hover_reward_is_the_step_reward_of_staying_put_and_a_function_of_the_positions():
    """`hover_reward(s)` (the potential of `--shaping hover`) is what a slot of hovering at s earns:
    a zero-action step's reward at the positions after it (users moved, UAVs did not)."""
    sc = load_scenario("paper-45")
    env = UavMecEnv(sc, num_envs=2, seed=3)
    env.reset()
    rng = np.random.default_rng(1)
    for t in range(40):
        a = np.zeros((2, 4, 2)) if t % 2 else rng.uniform(-0.5, 0.5, size=(2, 4, 2))
        _, r, _, info = env.step(a)
        expect = ph.hover_reward(env.uav_xy, env.user_xy, sc)
        if t % 2:
            assert (info["violations"] == 0).all()
            np.testing.assert_array_equal(r, expect)
        flight = np.mean(info["energy_flight_j"] / sc.energy_max_j, axis=1, keepdims=True)
        np.testing.assert_allclose(r, expect - flight - sc.penalty * info["violations"], rtol=0, atol=1e-12)
    # by hand for one UAV right above its only user: R = B log2(1 + p rho0 / (H^2 sigma2))
    one = load_scenario("paper-30")
    uav, user = np.array([[[50.0, 50.0]] * 4]), np.full((1, one.num_users, 2), 50.0)
    rate = ph.uav_rates(ph.associate(ph.channel_gain(ph.horizontal_distance(uav, user), one.altitude_m, one.rho0),
                                     one.users_per_uav),
                        np.full((1, one.num_users), math.log2(1 + one.user_power_w * one.rho0
                                                              / (one.altitude_m**2 * one.noise_w))),
                        one.bandwidth_hz, one.num_uavs)[0]
    own = rate / one.rate_max_bps - ph.compute_energy_j(rate, one) / one.energy_max_j
    np.testing.assert_allclose(ph.hover_reward(uav, user, one), np.broadcast_to(own.mean(1, keepdims=True), (1, 4)))


def test_observation_is_normalised_gather_of_state():
    sc = load_scenario("paper-30")
    env = UavMecEnv(sc, num_envs=2, seed=1)
    obs = env.reset()
    assert obs.shape == (2, 4, 2 * 4 + 2 * 30)
    s = env.state()
    for n in range(4):
        own = obs[:, n, :2]
        np.testing.assert_allclose(own, env.uav_xy[:, n] / 100.0 - 1.0)
        others = obs[:, n, 2:8].reshape(2, 3, 2)
        np.testing.assert_allclose(others, np.delete(env.uav_xy, n, axis=1) / 100.0 - 1.0)
        np.testing.assert_allclose(obs[:, n, 8:], s[:, 8:])
    assert obs.min() >= -1.0 and obs.max() <= 1.0


def test_corners_start_and_truncation_not_termination():
    sc = load_scenario("smoke")
    env = UavMecEnv(sc, num_envs=2, seed=3)
    env.reset()
    np.testing.assert_allclose(env.uav_xy[0], [[0.0, 0.0], [200.0, 0.0]])
    for t in range(sc.episode_slots):
        _, _, done, info = env.step(np.zeros((2, 2, 2)))
        assert done.all() == (t == sc.episode_slots - 1)
        assert not info["terminated"].any()
    assert info["truncated"].all()
    with pytest.raises(RuntimeError):
        env.step(np.zeros((2, 2, 2)))


def test_positions_are_read_only():
    env = UavMecEnv(load_scenario("smoke"), num_envs=1, seed=0)
    env.reset()
    with pytest.raises(ValueError):
        env.uav_xy[0, 0, 0] = 5.0
    with pytest.raises(ValueError):
        env.user_xy[0, 0, 0] = 5.0


def test_more_uavs_than_corners_start_on_the_perimeter():
    sc = load_scenario("paper-30", num_uavs=8, obstacles=[])
    xy = ph.initial_uav_xy(sc)
    assert xy.shape == (8, 2)
    on_edge = (np.isclose(xy, 0.0) | np.isclose(xy, 200.0)).any(axis=1)
    assert on_edge.all()
    assert len({tuple(p) for p in xy.round(6)}) == 8


def test_start_inset_moves_the_corners_inward():
    sc = load_scenario("paper-30", uav_start_inset_m=15.0)
    np.testing.assert_allclose(ph.initial_uav_xy(sc), [[15, 15], [185, 15], [15, 185], [185, 185]])
    np.testing.assert_allclose(ph.initial_uav_xy(load_scenario("paper-30"))[3], [200, 200])  # default: the corner
    with pytest.raises(UsageError, match="uav_start_inset_m"):
        load_scenario("paper-30", uav_start_inset_m=100.0)


def test_extra_uavs_never_share_a_corner_and_starts_closer_than_psi_are_refused():
    for n in range(5, 13):
        xy = ph.initial_uav_xy(load_scenario("paper-30", num_uavs=n, obstacles=[]))
        d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1)) + np.diag(np.full(n, np.inf))
        assert d.min() >= 40.0, n
    with pytest.raises(UsageError, match="closer than psi_m"):
        load_scenario("paper-30", num_uavs=12, obstacles=[], psi_m=70.0)  # 2 per edge: 66.7 m
