"""Invariants over random scenarios and actions (Hypothesis), batching and determinism."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pfdrl_cli.sim import UavMecEnv, load_scenario
from pfdrl_cli.sim import physics as ph

scenarios = st.builds(
    lambda n, m, cap, het, users_speed: load_scenario(
        "paper-30", num_uavs=n, num_users=m, users_per_uav=cap, heterogeneity=het,
        user_speed_max_mps=users_speed, episode_slots=12,
        obstacles=[] if n > 4 else None,  # extra UAVs start on the edges; keep them clear
    ),
    st.integers(1, 7), st.integers(1, 40), st.integers(1, 6), st.floats(0, 1), st.floats(0, 2),
)


@settings(max_examples=25, deadline=None)
@given(sc=scenarios, seed=st.integers(0, 2**31), scale=st.floats(0.1, 3.0), steer=st.sampled_from(["random", "seek"]))
def test_step_invariants(sc, seed, scale, steer):
    """`seek` flies every UAV at full speed toward its nearest obstacle (or, without obstacles,
    toward UAV 0), so 6e refusals and 6b proximity happen within the 12 slots; `random` draws
    Gaussian actions of any size (the unit-disc clip and the walls)."""
    E = 3
    env = UavMecEnv(sc, num_envs=E, seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    ob = np.asarray(sc.obstacles).reshape(-1, 3)
    fired = np.zeros(4, dtype=bool)
    for _ in range(sc.episode_slots):
        old, old_users = env.uav_xy.copy(), env.user_xy.copy()
        a = rng.normal(size=(E, sc.num_uavs, 2)) * scale
        if steer == "seek":
            if len(ob):
                d_ob = np.linalg.norm(old[:, :, None, :] - ob[None, None, :, :2], axis=-1)
                goal = ob[d_ob.argmin(-1), :2]  # [E, N, 2]
            else:
                goal = np.broadcast_to(old[:, :1], old.shape)
            a = (goal - old) / np.maximum(np.linalg.norm(goal - old, axis=-1, keepdims=True), 1e-9) + 0.1 * a
        obs, r, done, info = env.step(a)
        xy, users = env.uav_xy, env.user_xy
        flags = info["violation_flags"]
        fired |= flags.any(axis=(0, 1))
        # 6c-6d: never outside the area
        assert (xy >= 0).all() and (xy <= sc.area_m).all()
        assert (users >= 0).all() and (users <= sc.area_m).all()
        # 6e: never inside an obstacle's safe zone; a refused move leaves the UAV where it was
        if len(ob):
            d = np.sqrt(((xy[:, :, None, :] - ob[None, None, :, :2]) ** 2).sum(-1))
            assert (d >= ob[:, 2] + sc.phi_m - 1e-9).all()
            refused = flags[..., ph.C_6E_OBSTACLE]
            assert np.array_equal(xy[refused], old[refused])
        # 6b: flagged exactly where another UAV is closer than psi after the moves
        gap = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
        gap[:, np.arange(sc.num_uavs), np.arange(sc.num_uavs)] = np.inf
        assert np.array_equal(flags[..., ph.C_6B_UAV_DISTANCE], (gap < sc.psi_m).any(-1))
        # speeds: UAV <= v_max, users <= their max
        assert (np.linalg.norm(xy - old, axis=-1) <= sc.uav_speed_max_mps * sc.slot_s + 1e-9).all()
        assert (np.linalg.norm(users - old_users, axis=-1) <= sc.user_speed_max_mps * sc.slot_s + 1e-9).all()
        # association: capacity and exclusivity, everyone servable is served
        served = info["served"]
        for e in range(E):
            counts = np.bincount(served[e][served[e] >= 0], minlength=sc.num_uavs)
            assert counts.max(initial=0) <= sc.users_per_uav
            assert (served[e] >= 0).sum() == min(sc.num_users, sc.num_uavs * sc.users_per_uav)
        assert (info["rate_bps"] >= 0).all() and (info["rate_bps"] <= sc.rate_max_bps + 1e-6).all()
        energy = info["energy_flight_j"] + info["energy_compute_j"]
        assert (energy <= sc.energy_max_j + 1e-9).all()
        assert np.array_equal(info["violations"], flags.sum(-1))
        assert obs.min() >= -1 - 1e-12 and obs.max() <= 1 + 1e-12
        assert np.isfinite(r).all()
    if steer == "seek" and len(ob) and sc.num_uavs <= 4:  # from the corners, 81 m or less to an obstacle's zone
        assert fired[ph.C_6E_OBSTACLE], "seeking UAVs never reached an obstacle's safe zone: the 6e checks were idle"


def _rollout(sc, E, seed, actions):
    env = UavMecEnv(sc, num_envs=E, seed=seed)
    env.reset()
    out = []
    for a in actions:
        obs, r, done, info = env.step(a)
        out.append((obs.copy(), r.copy(), info["rate_bps"].copy(), info["served"].copy()))
    return env, out


def test_batched_step_equals_each_environment_alone():
    sc = load_scenario("paper-45", episode_slots=25)
    E = 5
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(25, E, 4, 2))
    env, batched = _rollout(sc, E, seed=11, actions=actions)
    seeds = env.env_seeds.copy()
    for e in range(E):
        alone = UavMecEnv(sc, num_envs=1, seed=999)
        alone.reset(env_seeds=[seeds[e]])
        for t in range(25):
            obs, r, _, info = alone.step(actions[t, e : e + 1])
            assert np.array_equal(obs[0], batched[t][0][e])
            assert np.array_equal(r[0], batched[t][1][e])
            assert np.array_equal(info["rate_bps"][0], batched[t][2][e])
            assert np.array_equal(info["served"][0], batched[t][3][e])


def test_same_seed_bit_identical_different_seeds_differ():
    sc = load_scenario("paper-30", episode_slots=20)
    actions = np.random.default_rng(2).uniform(-1, 1, size=(20, 2, 4, 2))
    _, a = _rollout(sc, 2, 7, actions)
    _, b = _rollout(sc, 2, 7, actions)
    _, c = _rollout(sc, 2, 8, actions)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[-1][0], c[-1][0])


def test_successive_resets_draw_fresh_episodes():
    env = UavMecEnv(load_scenario("smoke"), num_envs=2, seed=0)
    env.reset()
    first = env.env_seeds.copy(), env.user_xy.copy()
    env.reset()
    assert not np.array_equal(first[0], env.env_seeds)
    assert first[0][0] != first[0][1]
    assert not np.array_equal(first[1], env.user_xy)


def test_heterogeneity_knob_moves_users_into_hotspots():
    def spread(h):
        sc = load_scenario("hetero-30", heterogeneity=h, num_users=400)
        env = UavMecEnv(sc, num_envs=4, seed=3)
        env.reset()
        centres = np.array([[hs.x_m, hs.y_m] for hs in sc.hotspots])
        d = np.linalg.norm(env.user_xy[:, :, None, :] - centres[None, None], axis=-1).min(-1)
        return d.mean(), (env.home >= 0).mean()

    d0, hot0 = spread(0.0)
    d1, hot1 = spread(1.0)
    assert hot0 == 0.0 and hot1 == 1.0
    assert d1 < 0.6 * d0  # users concentrate near the hotspot centres


def test_hotspot_users_move_slower_where_the_region_says_so():
    sc = load_scenario("hetero-30", num_users=300, episode_slots=50)
    env = UavMecEnv(sc, num_envs=1, seed=4)
    env.reset()
    speeds = np.linalg.norm(env._user_step[0], axis=-1) / sc.slot_s  # [T, M] drawn at reset
    slow = env.home[0] == 0  # south-west hotspot: speed_scale 0.5
    assert speeds[:, slow].max() <= 0.5 * sc.user_speed_max_mps + 1e-12
    assert speeds.max() <= sc.user_speed_max_mps + 1e-12
