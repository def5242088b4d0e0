"""The action shield (pfdrl_cli/sim/shield.py): safety invariants, minimality, hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfdrl_cli.sim import UavMecEnv, load_scenario
from pfdrl_cli.sim import physics as ph
from pfdrl_cli.sim.shield import shield_actions, shielded

SC = load_scenario("paper-45")


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), scale=st.floats(0.05, 3.0), psi=st.floats(0.0, 40.0))
def test_shielded_episode_breaks_no_constraint(seed, scale, psi):
    """From the safe start, shielded random actions never break 6b-6e in any slot."""
    sc = load_scenario("paper-45", psi_m=psi, episode_slots=40)
    env = UavMecEnv(sc, num_envs=4, seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    for _ in range(sc.episode_slots):
        # bias toward the walls and the first obstacle so the rules are exercised
        target = np.where(rng.random((4, sc.num_uavs, 1)) < 0.5, 200.0, np.array(sc.obstacles[0][:2]))
        a = (target - env.uav_xy) / 10.0 + rng.normal(size=(4, sc.num_uavs, 2)) * scale
        safe = shield_actions(env.uav_xy, a, sc)
        assert safe.dtype == np.float32 and np.linalg.norm(safe, axis=-1).max() <= 1.0 + 1e-6
        _, _, _, info = env.step(safe)
        assert info["violations"].sum() == 0


def test_safe_actions_pass_unchanged():
    """Far from walls, zones and other UAVs the shield is the identity (up to float32)."""
    xy = np.array([[[100.0, 100.0], [160.0, 100.0], [100.0, 80.0], [130.0, 60.0]]])
    a = np.array([[[0.3, -0.4], [-0.2, 0.1], [0.0, 0.0], [0.5, 0.5]]])
    np.testing.assert_array_equal(shield_actions(xy, a, SC), a.astype(np.float32))


def test_wall_clamps_only_the_outward_component():
    xy = np.array([[[200.0, 100.0], [0.0, 0.0], [195.0, 40.0], [100.0, 100.0]]])
    a = np.array([[[0.5, 0.5], [-0.3, 0.4], [0.8, 0.0], [0.0, 0.0]]])
    out = shield_actions(xy, a, SC)
    assert out[0, 0, 0] == 0.0 and out[0, 0, 1] == np.float32(0.5)  # slides along x = 200
    assert out[0, 1, 0] == 0.0 and out[0, 1, 1] == np.float32(0.4)
    assert 0.49 < out[0, 2, 0] <= 0.5  # stops just inside the wall (5 m of a 10 m step)


def test_obstacle_move_stops_at_the_zone_and_slides():
    """A head-on move into a safe zone stops at its edge; an oblique one slides along it."""
    cx, cy, r = SC.obstacles[3]  # (145, 145, 10): safe radius 20
    R = r + SC.phi_m
    xy = np.array([[[cx - R - 4.0, cy], [cx - 5.0, cy - R - 4.0], [20.0, 180.0], [180.0, 20.0]]])
    a = np.array([[[1.0, 0.0], [0.6, 0.8], [0.0, 0.0], [0.0, 0.0]]])
    out = shield_actions(xy, a, SC).astype(np.float64)
    end = xy + out * 10.0
    dist = np.hypot(end[0, :2, 0] - cx, end[0, :2, 1] - cy)
    assert np.all(dist >= R)  # outside the zone
    assert dist[0] < R + 0.01 and dist[1] < R + 1.0  # head-on: on the edge; oblique: a tangent away
    assert out[0, 0, 0] == pytest.approx(0.4, abs=1e-3) and abs(out[0, 0, 1]) < 1e-6  # head-on: stop
    ray = np.linspace(0.0, 1.0, 100_001)[:, None] * a[0, 1] * 10.0 + xy[0, 1]
    stop = np.argmax(np.hypot(ray[:, 0] - cx, ray[:, 1] - cy) < R) / 100_000  # where the ray meets the zone
    assert np.linalg.norm(out[0, 1]) > stop + 0.1  # oblique: the blocked part continues along the tangent


def test_uav_pairs_keep_psi_with_simultaneous_moves():
    """Two UAVs flying straight at each other both stop psi / 2 short of their bisector."""
    xy = np.array([[[90.0, 100.0], [112.0, 100.0], [20.0, 180.0], [180.0, 20.0]]])
    a = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    out = shield_actions(xy, a, SC).astype(np.float64)
    new, flags = ph.move_uavs(xy, out, SC)
    assert not flags.any()
    assert np.linalg.norm(new[0, 0] - new[0, 1]) == pytest.approx(SC.psi_m, abs=0.01)


def test_shielded_policy_decodes_positions_from_the_observation():
    env = UavMecEnv(SC, num_envs=2, seed=3)
    obs = env.reset()

    def outward(o, t):
        return np.full(o.shape[:2] + (2,), -1.0)

    direct = shield_actions(env.uav_xy, outward(obs, 0), SC)
    np.testing.assert_array_equal(shielded(outward, SC)(obs, 0), direct)
    assert direct[:, 0].tolist() == [[0.0, 0.0], [0.0, 0.0]]  # UAV 0 starts in the (0, 0) corner


def test_psi_zero_single_uav_and_no_obstacles_leave_free_moves_alone():
    xy = np.array([[[100.0, 100.0], [104.0, 100.0], [20.0, 180.0], [180.0, 20.0]]])
    a = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    np.testing.assert_array_equal(shield_actions(xy, a, load_scenario("paper-45", psi_m=0.0)), a.astype(np.float32))
    one = load_scenario("paper-30", num_uavs=1, obstacles=[])
    np.testing.assert_array_equal(shield_actions(np.array([[[50.0, 50.0]]]), np.array([[[0.6, -0.8]]]), one),
                                  np.array([[[0.6, -0.8]]], dtype=np.float32))


def test_non_finite_actions_hover():
    xy = np.array([[[100.0, 100.0], [150.0, 100.0], [20.0, 180.0], [180.0, 20.0]]])
    a = np.array([[[np.nan, 0.0], [np.inf, 0.0], [0.2, 0.2], [0.0, 0.0]]])
    out = shield_actions(xy, a, SC)
    assert np.isfinite(out).all() and not out[0, :2].any() and out[0, 2].tolist() == pytest.approx([0.2, 0.2])


@pytest.mark.parametrize("n", [1, 2, 5, 6, 7, 8, 12])
def test_any_uav_count_starts_apart_and_mostly_moves(n):
    """Starts are distinct and psi apart for every N; shielded random moves rarely hover."""
    sc = load_scenario("paper-30", num_uavs=n, obstacles=[], episode_slots=30)
    env = UavMecEnv(sc, num_envs=8, seed=n)
    env.reset()
    rng = np.random.default_rng(n)
    hovered = 0
    for _ in range(sc.episode_slots):
        safe = shield_actions(env.uav_xy, rng.uniform(-1, 1, (8, n, 2)), sc)
        hovered += int((np.abs(safe).sum(-1) == 0).sum())
        _, _, _, info = env.step(safe)
        assert info["violations"].sum() == 0
    assert hovered < 0.1 * 8 * n * sc.episode_slots


def test_uav_between_two_neighbours_keeps_both():
    xy = np.array([[[100.0, 100.0], [112.0, 100.0], [88.0, 100.0], [100.0, 112.0]]])
    a = np.array([[[0.7, 0.7], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0]]])
    out = shield_actions(xy, a, SC).astype(np.float64)
    _, flags = ph.move_uavs(xy, out, SC)
    assert not flags.any()
