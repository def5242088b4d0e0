"""Compare metrics on synthetic curves with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from pfdrl_cli.analysis import metrics as mt


def test_block_means_are_the_papers_ten_episode_points():
    c = np.arange(25, dtype=float)
    np.testing.assert_allclose(mt.block_means(c), [4.5, 14.5, 22.0])


def test_final_return_is_mean_of_last_tenth():
    c = np.concatenate([np.zeros(90), np.full(10, 7.0)])
    assert mt.final_return(c) == 7.0


def test_curve_that_converges_at_episode_120_gives_120():
    rng = np.random.default_rng(0)
    c = np.where(np.arange(400) < 120, 30.0, 190.0) + rng.normal(0, 1.0, 400)
    conv = mt.convergence_episode(c)
    assert conv.episode == 120 and conv.settled


def test_ramp_converges_when_it_passes_ninety_percent():
    # linear from 0 at episode 0 to 100 at episode 200, then flat: 90% of the rise at episode 180
    c = np.concatenate([np.linspace(0, 100, 200, endpoint=False), np.full(200, 100.0)])
    assert mt.convergence_episode(c).episode == 180


def test_a_dip_below_the_threshold_resets_convergence():
    c = np.full(300, 100.0)
    c[:50] = 0.0
    c[150:160] = 0.0  # a collapse after first reaching the level
    assert mt.convergence_episode(c).episode == 160


def test_unsettled_curve_has_no_convergence_episode():
    c = np.concatenate([np.zeros(100), np.tile([50.0] * 10 + [150.0] * 10, 10)])
    conv = mt.convergence_episode(c)
    assert conv.episode is None and not conv.settled


def test_gains_match_the_papers_definitions():
    assert mt.return_gain(114.5, 100.0) == pytest.approx(0.145)
    assert mt.return_gain(-80.0, -100.0) == pytest.approx(0.2)  # less negative is a gain
    # 115.4%: the baseline takes 2.154x as long
    assert mt.convergence_gain(t_base=280.0, t_new=130.0) == pytest.approx(1.1538, abs=1e-4)
    assert mt.threshold_episode(np.r_[np.zeros(50), np.ones(50)], 0.5) == 50


def test_bootstrap_ci_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    hits = 0
    trials = 200
    for i in range(trials):
        x = rng.normal(5.0, 2.0, size=10)
        lo, hi = mt.bootstrap_ci(x, n_resamples=500, seed=i)
        hits += lo <= 5.0 <= hi
    # percentile bootstrap with n = 10 under-covers a little (~91-93% in theory); it must still be
    # near 95% (measured with these seeds: 0.895)
    assert 0.88 <= hits / trials <= 0.98


def test_probability_of_improvement_and_iqm():
    assert mt.probability_of_improvement(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert mt.probability_of_improvement(np.array([1.0, 2.0]), np.array([1.0, 2.0])) == 0.5
    assert mt.iqm(np.array([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5])) == pytest.approx(1.75)


def test_gain_ci_brackets_the_point_estimate_with_the_width_its_level_implies():
    rng = np.random.default_rng(2)
    new, base = rng.normal(115, 3, 10), rng.normal(100, 3, 10)
    point, lo, hi = mt.gain_ci(new, base)
    assert lo < point < hi
    assert point == pytest.approx(new.mean() / base.mean() - 1.0)
    # the delta method's standard error of mean(new) / mean(base) - 1 sets the width of a 95%
    # interval (2 x 1.96 SE); the percentile bootstrap at n = 10 comes out a little narrower
    ratio = new.mean() / base.mean()
    se = np.sqrt(new.var(ddof=1) / 10 + ratio**2 * base.var(ddof=1) / 10) / base.mean()
    assert 0.6 < (hi - lo) / (2 * 1.96 * se) < 1.2
    _, lo50, hi50 = mt.gain_ci(new, base, confidence=0.5)
    assert lo < lo50 < point < hi50 < hi and 0.25 < (hi50 - lo50) / (hi - lo) < 0.45  # normal: 0.674 / 1.96
    # convergence: T_base / T_new - 1 of the mean episodes, 150 / 80 - 1 = 0.875
    point_c, lo_c, hi_c = mt.gain_ci(np.array([70.0, 80.0, 90.0]), np.array([150.0, 140.0, 160.0]), "convergence")
    assert point_c == pytest.approx(0.875) and 0.5 < lo_c < point_c < hi_c
    s = mt.summarize(new)
    assert s["n"] == 10 and s["ci_low"] < s["mean"] < s["ci_high"]
