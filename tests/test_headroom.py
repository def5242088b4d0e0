"""The headroom ladder: the analytic bound, the planner as a lower bound, the baselines as evaluate runs them."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pfdrl_cli.analysis import headroom as hr
from pfdrl_cli.cli import main
from pfdrl_cli.rollout import EVAL_SEED
from pfdrl_cli.sim import UavMecEnv, load_scenario
from pfdrl_cli.sim.baselines import nearest_policy

SMOKE = load_scenario("smoke")


def test_upper_bound_is_every_uav_at_r_max_with_zero_energy_per_slot():
    # by hand: eq 7 with R_n = R_max and E = 0 is 1 per slot, so T per episode
    assert hr.upper_bound(load_scenario("paper-45")) == 200.0
    assert hr.upper_bound(SMOKE) == 20.0
    # fewer users than UAVs: at most 2 of 4 UAVs serve anyone; the team mean is 2/4 per slot
    assert hr.upper_bound(load_scenario("paper-30", num_users=2)) == 100.0


def test_no_slot_ever_beats_the_bound_even_directly_above_the_users():
    """The bound is attained only with R_n = R_max: a UAV exactly above its only user, no energy."""
    sc = load_scenario("smoke", num_users=2, users_per_uav=1, user_speed_max_mps=0.0)
    env = UavMecEnv(sc, 1, seed=0)
    env.reset(env_seeds=[3])
    env._uav_xy[:] = env.user_xy  # each UAV directly above one user (d = 0 in eq 2)
    r = env.hover_reward()
    assert np.all(r <= hr.upper_bound(sc) / sc.episode_slots)
    # what is left is eq 5's compute energy at R_max, so the bound is tight up to that
    np.testing.assert_allclose(r, 1.0 - sc.gamma_c * sc.cycles_per_bit * sc.rate_max_bps * sc.cpu_hz**2
                               / sc.energy_max_j)


def test_default_horizon_covers_the_crossing_time():
    for name in ("paper-45", "smoke"):
        sc = load_scenario(name)
        assert hr.default_horizon(sc) * 0.5 * sc.uav_speed_max_mps * sc.slot_s >= sc.area_m
    assert hr.default_horizon(load_scenario("paper-45")) == 40  # 200 m at 5 m/s


def test_plan_menu_reaches_every_distance_up_to_the_horizon():
    cfg = hr.PlannerConfig()
    acts, slots = hr.plan_menu(SMOKE, cfg, horizon=40)
    assert np.all(acts[0] == 0) and slots[0] == 0  # hover
    assert slots.max() == 40 and set(slots[1:]) == {1, 2, 4, 8, 16, 32, 40}
    assert len(acts) == 1 + cfg.directions * len(cfg.speeds) * 7
    np.testing.assert_allclose(np.sort(np.unique(np.round(np.hypot(*acts[1:].T), 12))), sorted(cfg.speeds))


def test_planner_is_at_least_nearest_on_a_small_case():
    seeds = hr.world_seeds(4)
    plan = next(ev["returns"] for ev in hr.planner_batch(SMOKE, seeds, hr.PlannerConfig()) if ev["kind"] == "returns")
    near = hr.baseline_returns(SMOKE, "nearest", 4)
    assert plan.shape == near.shape == (4,)
    assert plan.mean() >= near.mean()
    assert np.all(plan <= hr.upper_bound(SMOKE))


def test_planner_return_is_what_its_actions_earn_in_the_simulator():
    """The planner's number is a lower bound on the optimum only if it is an ordinary episode's
    return: the same worlds stepped by UavMecEnv. Nearest through the same accounting agrees with
    baseline_returns, so both sides of the ladder sum eq 7 alike."""
    seeds = hr.world_seeds(2)
    env = UavMecEnv(SMOKE, 2, seed=EVAL_SEED)
    obs = env.reset(env_seeds=seeds)
    total = np.zeros(2)
    for _ in range(SMOKE.episode_slots):
        obs, r, _, _ = env.step(nearest_policy(obs, SMOKE, np.random.default_rng(0)).astype(np.float32))
        total += r.mean(axis=1)
    np.testing.assert_allclose(total, hr.baseline_returns(SMOKE, "nearest", 2))


@pytest.mark.parametrize("policy", ["random", "hover", "nearest"])
def test_baselines_reproduce_pfdrl_evaluate_on_the_same_worlds(tmp_path, capsys, policy):
    res = hr.run_ladder(SMOKE, worlds=3, planner=None)
    assert main(["evaluate", "--policy", policy, "--scenario", "smoke", "--episodes", "3", "--seed", str(EVAL_SEED),
                 "--record", "summary", "--out", str(tmp_path / "ev"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert res["rungs"][policy]["mean"] == pytest.approx(ev["mean_return"], rel=1e-12)


def test_cli_json_ladder(capsys):
    assert main(["scenarios", "--headroom", "smoke", "--worlds", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["seed"] == EVAL_SEED and out["worlds"] == 3
    res = out["scenarios"]["smoke"]
    rungs = res["rungs"]
    assert list(rungs) == ["random", "hover", "nearest", "planner", "upper_bound"]
    for name, r in rungs.items():
        assert len(r["per_world"]) == 3
        assert r["mean"] == pytest.approx(np.mean(r["per_world"]))
        assert r["ci_low"] <= r["mean"] <= r["ci_high"]
        assert r["of_bound"] == pytest.approx(r["mean"] / 20.0)
        assert r["mean"] <= 20.0, name
    assert rungs["upper_bound"]["mean"] == 20.0
    assert res["planner"]["horizon"] == hr.default_horizon(SMOKE)
    gain = np.mean(np.array(rungs["planner"]["per_world"]) - rungs["nearest"]["per_world"]) / rungs["nearest"]["mean"]
    assert res["planner_gain_over_nearest"]["mean"] == pytest.approx(gain)


def test_cli_table_and_no_planner(capsys):
    assert main(["scenarios", "--headroom", "smoke", "--worlds", "2", "--no-planner"]) == 0
    out = capsys.readouterr().out
    assert "smoke" in out and "upper bound" in out and "20" in out


@pytest.mark.parametrize("argv, needle", [
    (["scenarios", "--headroom", "nope"], "unknown scenario 'nope'"),
    (["scenarios", "--headroom", "smoke", "--worlds", "0"], "--worlds must be >= 1"),
    (["scenarios", "--headroom", "smoke", "--horizon", "0"], "--horizon must be >= 1"),
    (["scenarios", "smoke", "--worlds", "3"], "need --headroom"),
    (["scenarios", "smoke", "--foresight", "none"], "need --headroom"),
    (["scenarios", "--headroom", "smoke", "--foresight", "users"], "--foresight must be one of moves, none"),
    (["scenarios", "--headroom", "smoke", "--foresight", "none", "--no-planner"], "which --no-planner skips"),
    (["scenarios", "no/such.toml", "--headroom"], "no such file"),
])
def test_bad_input_is_one_usage_line(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pfdrl: error:") and needle in err[0]


def test_mean_ci_is_the_student_t_interval():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    m, lo, hi = hr.mean_ci(x)
    half = 3.182446305284263 * x.std(ddof=1) / 2  # t_{0.975, 3}
    assert (m, lo, hi) == pytest.approx((2.5, 2.5 - half, 2.5 + half))
    assert hr.mean_ci(np.array([5.0])) == (5.0, 5.0, 5.0)


def test_the_planner_sees_the_users_where_the_simulator_will_put_them():
    sc = load_scenario("moving-45")
    env = UavMecEnv(sc, 2, seed=EVAL_SEED)
    env.reset(env_seeds=hr.world_seeds(2))
    for _ in range(3):
        env.step(np.zeros((2, sc.num_uavs, 2)))
    h = np.array([1, 4, 9])
    told = hr._future_users(env, 3, h, sc)  # [E, P, M, 2] after slots 3, 6, 11 (h slots from t = 3)
    for k in range(1, 10):
        env.step(np.zeros((2, sc.num_uavs, 2)))
        if k in h:
            np.testing.assert_array_equal(told[:, list(h).index(k)], env.user_xy)


def _planned(sc, foresight: str, worlds: int = 3) -> np.ndarray:
    cfg = hr.PlannerConfig(foresight=foresight)
    return next(ev["returns"] for ev in hr.planner_batch(sc, hr.world_seeds(worlds), cfg) if ev["kind"] == "returns")


def test_a_planner_without_foresight_plans_on_the_users_where_they_stand():
    """With the users standing still, knowing their moves tells nothing: both planners fly the
    same plans. With users that move (smoke's random walks) the told planner does better."""
    still = dataclasses.replace(SMOKE, user_speed_max_mps=0.0)
    np.testing.assert_array_equal(_planned(still, "none"), _planned(still, "moves"))
    env = UavMecEnv(SMOKE, 2, seed=EVAL_SEED)
    env.reset(env_seeds=hr.world_seeds(2))
    env.step(np.zeros((2, SMOKE.num_uavs, 2)))
    standing = hr._standing_users(env, np.array([1, 4, 9]))
    assert standing.shape == (2, 3, SMOKE.num_users, 2)
    for j in range(3):
        np.testing.assert_array_equal(standing[:, j], env.user_xy)
    told, blind = _planned(SMOKE, "moves", 4), _planned(SMOKE, "none", 4)
    assert not np.array_equal(told, blind) and told.mean() > blind.mean()


def test_cli_foresight_none_is_recorded_and_labelled(capsys):
    assert main(["scenarios", "--headroom", "smoke", "--worlds", "2", "--foresight", "none", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["scenarios"]["smoke"]
    assert res["planner"]["foresight"] == "none"
    assert main(["scenarios", "--headroom", "smoke", "--worlds", "2", "--foresight", "none"]) == 0
    assert "planner (no foresight)" in capsys.readouterr().out


def test_ladder_reports_progress_up_to_its_total_then_the_result():
    events = list(hr.ladder(SMOKE, worlds=2))
    progress = [ev for ev in events if ev["kind"] == "progress"]
    assert events[-1]["kind"] == "ladder" and events[-2] == progress[-1]
    done = [ev["done"] for ev in progress]
    assert done == sorted(done) and done[-1] == progress[0]["total"] == 3 + SMOKE.episode_slots
    assert {ev["stage"] for ev in progress} == {"random", "hover", "nearest", "planner", "done"}
