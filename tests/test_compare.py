"""`pfdrl compare`: a tiny grid end to end (local and Ray), skip/resume, --from, real figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pfdrl_cli.analysis.grid import Cell, read_results, write_results
from pfdrl_cli.cli import main

TINY = ["compare", "--scenario", "smoke", "--preset", "smoke", "--seeds", "2", "--episodes", "4",
        "--checkpoint-every", "2", "--algos", "maddpg,f-maddpg,pf-maddpg"]


def _is_png(p: Path) -> bool:
    import matplotlib.image as mpimg

    if p.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
        return False
    img = mpimg.imread(p)
    return img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100 and float(img.std()) > 0.01


def test_tiny_compare_end_to_end_then_skip_then_from(tmp_path: Path, capsys):
    out = tmp_path / "cmp"
    assert main([*TINY, "--jobs", "2", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sc = report["scenarios"]["smoke"]
    assert set(sc["algorithms"]) == {"maddpg", "f-maddpg", "pf-maddpg"}
    assert sc["algorithms"]["maddpg"]["seeds"] == [0, 1]
    assert set(sc["table1"]) == {"maddpg", "f-maddpg"}
    for name in ("report.md", "report.json", "curves.csv"):
        assert (out / name).is_file()
    pngs = sorted(out.glob("*.png"))
    assert {p.name.split("_")[0] for p in pngs} >= {"fig2", "fig3", "trajectory"}
    assert all(_is_png(p) for p in pngs)
    # every cell is an ordinary run directory with a log, checkpoints and a compact result file
    for algo in ("maddpg", "f-maddpg", "pf-maddpg"):
        for s in (0, 1):
            d = out / "smoke" / algo / f"s{s}"
            assert {"run.mcap", "results.json", "summary.json"} <= {p.name for p in d.iterdir()}
            res = read_results(d / "results.json")
            assert len(res.curve) == 4
            # the local return splits the same eq 7 reward by UAV: equal means over UAVs
            assert res.local_return is not None and res.local_return.shape == res.returns.shape
            np.testing.assert_allclose(res.local_return.mean(1), res.returns.mean(1), rtol=1e-5, atol=1e-3)
    assert len(sc["table1"]["maddpg"]["per_uav_local_return_gain"]) == 2
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("run.mcap")}
    # the same command again skips every finished run
    assert main([*TINY, "--jobs", "2", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("run.mcap")} == mtimes
    assert again["scenarios"]["smoke"]["table1"] == sc["table1"]
    # the report rebuilds from the result files alone (logs deleted)
    for p in out.rglob("run*.mcap"):
        p.unlink()
    rebuilt = tmp_path / "rebuilt"
    assert main(["compare", "--from", str(out), "--out", str(rebuilt), "--json"]) == 0
    from_files = json.loads(capsys.readouterr().out)
    assert from_files["scenarios"]["smoke"]["table1"] == sc["table1"]
    assert (rebuilt / "report.md").is_file()


def test_fig3_local_returns_need_no_slots(tmp_path: Path, capsys):
    """--record summary (the study's mode) keeps each UAV's local return: from the episode summaries."""
    out = tmp_path / "cmp"
    assert main(["compare", "--scenario", "smoke", "--preset", "smoke", "--seeds", "1", "--episodes", "3",
                 "--algos", "maddpg,pf-maddpg", "--record", "summary", "--no-figures",
                 "--out", str(out), "--json"]) == 0
    t1 = json.loads(capsys.readouterr().out)["scenarios"]["smoke"]["table1"]["maddpg"]
    assert t1["per_uav_local_return_gain"] is not None
    res = read_results(out / "smoke" / "pf-maddpg" / "s0" / "results.json")
    assert res.local_return is not None and res.local_return.shape == res.returns.shape
    np.testing.assert_allclose(res.local_return.mean(1), res.returns.mean(1), rtol=1e-5, atol=1e-3)


def test_batched_seeds_equal_runs_alone(tmp_path: Path, capsys):
    # 8 episodes of 20 slots: past the smoke preset's 100-step warm-up, so gradient steps, noisy
    # actions from each run's own noise stream and aggregations are all in what is compared
    from pfdrl_cli.record import open_log

    base = ["compare", "--scenario", "smoke", "--preset", "smoke", "--seeds", "2", "--episodes", "8",
            "--algos", "pf-maddpg", "--checkpoint-every", "0", "--jobs", "1", "--no-figures", "--json"]
    assert main([*base, "--batch-runs", "auto", "--out", str(tmp_path / "batched")]) == 0
    assert main([*base, "--batch-runs", "off", "--out", str(tmp_path / "alone")]) == 0
    capsys.readouterr()
    returns = []
    for s in (0, 1):
        run = Path("smoke") / "pf-maddpg" / f"s{s}"
        a = read_results(tmp_path / "batched" / run / "results.json")
        b = read_results(tmp_path / "alone" / run / "results.json")
        np.testing.assert_array_equal(a.returns, b.returns)  # bit-exact on CPU (docs/performance.md)
        returns.append(a.returns)
        for kind in ("batched", "alone"):
            losses = np.array([m["critic_loss"] for m in open_log(tmp_path / kind / run).train_metrics()])
            assert np.isfinite(losses[-3:]).all() and (losses[-3:] > 0).all()  # the updates ran
    assert not np.array_equal(returns[0], returns[1])  # two seeds, not one twice


def _synthetic(tmp_path: Path, algo: str, seed: int, level: float, t_conv: int, alpha: float | None = None,
               local_share: list[float] | None = None, alpha_trace: np.ndarray | None = None) -> None:
    cell = Cell("paper-30", "paper-30", None, None, algo, alpha, seed, 200, "cpu")
    d = cell.run_dir(tmp_path)
    d.mkdir(parents=True)
    curve = np.where(np.arange(200) < t_conv, 0.5 * level, level)
    eps = [{"episode": t, "return": [curve[t]] * 4, "avg_rate_bps": 1e7, "energy_j": [1.0] * 4,
            "violations": [0] * 4} for t in range(200)]
    local = None if local_share is None else np.outer(curve, local_share)
    extra = {} if alpha_trace is None else {"alpha": alpha_trace.tolist()}
    write_results(d, cell, eps, 1.0, extra, local_return=local)


def test_report_shows_the_learned_alpha_of_apf_maddpg_over_training(tmp_path: Path, capsys):
    for s in range(2):
        _synthetic(tmp_path, "maddpg", s, 100.0, 150)
        trace = np.tile(np.linspace(0.5, 0.5 + 0.4 * (s + 1) / 2, 200)[:, None], (1, 4))  # to 0.7 and 0.9
        trace[:, 3] = 0.5  # one agent keeps alpha_init
        _synthetic(tmp_path, "apf-maddpg", s, 101.0, 150, alpha_trace=trace)
    assert main(["compare", "--from", str(tmp_path), "--out", str(tmp_path / "rep"), "--json", "--no-figures"]) == 0
    st = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]["algorithms"]["apf-maddpg"]
    ab = st["alpha_blocks"]
    assert ab["episode"][0] == 0 and ab["episode"][-1] == 199
    assert ab["mean"][0] == pytest.approx(0.5) and ab["min"][-1] == pytest.approx(0.5)
    assert ab["max"][-1] == pytest.approx(0.9) and ab["mean"][-1] == pytest.approx((0.7 * 3 + 0.9 * 3 + 1.0) / 8)
    assert st["alpha_final"] == pytest.approx([0.8, 0.8, 0.8, 0.5])
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Learned alpha_n of apf-maddpg" in md and "| 0.72 [0.50, 0.90] |" in md


def test_learned_alpha_sample_points_cover_short_and_uneven_budgets():
    from pfdrl_cli.analysis.report import _alpha_blocks

    for T in (1, 5, 25, 200):
        ab = _alpha_blocks([np.linspace(0.5, 1.0, T)[:, None] * np.ones((1, 4))])
        assert ab["episode"][0] == 0 and ab["episode"][-1] == T - 1 and min(ab["episode"]) >= 0
        assert len(ab["episode"]) == len(set(ab["episode"])) and ab["mean"][-1] == pytest.approx(1.0 if T > 1 else 0.5)


def test_report_from_result_files_gives_known_gains(tmp_path: Path, capsys):
    for s in range(4):
        _synthetic(tmp_path, "maddpg", s, 100.0, 150)
        _synthetic(tmp_path, "pf-maddpg", s, 114.5, 70)
    assert main(["compare", "--from", str(tmp_path), "--json", "--no-figures"]) == 0
    t1 = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]["table1"]["maddpg"]
    assert t1["return_gain"] == pytest.approx(0.145)
    assert t1["convergence_gain"] == pytest.approx(150 / 70 - 1)
    assert t1["probability_of_improvement"] == 1.0


def test_a_seed_that_never_converges_counts_at_the_budget(tmp_path: Path, capsys):
    for s in range(3):
        _synthetic(tmp_path, "pf-maddpg", s, 110.0, 50)
    _synthetic(tmp_path, "maddpg", 0, 100.0, 100)
    _synthetic(tmp_path, "maddpg", 1, 100.0, 100)
    _synthetic(tmp_path, "maddpg", 2, 100.0, 195)  # still jumping in the last 10%: not settled
    assert main(["compare", "--from", str(tmp_path), "--out", str(tmp_path / "rep"), "--json", "--no-figures"]) == 0
    sc = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]
    assert sc["algorithms"]["maddpg"]["convergence_per_seed"][2] is None
    assert sc["algorithms"]["maddpg"]["convergence_status_per_seed"] == ["converged", "converged", "not settled"]
    t1 = sc["table1"]["maddpg"]
    assert t1["converged_seeds"] == [3, 2]
    assert t1["convergence_gain"] == pytest.approx((100 + 100 + 200) / 3 / 50 - 1)  # censored at T = 200
    assert t1["convergence_gain_bound"] == "lower"  # the baseline's T_conv is at least that: so is the gain
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| 100 (2/3; 1 not settled) |" in md and f"| >= {100 * t1['convergence_gain']:+.1f}% [" in md


def test_no_convergence_gain_when_both_algorithms_have_seeds_that_did_not_converge(tmp_path: Path, capsys):
    for s in range(3):  # one seed of each still jumping in the last 10%: the gain is bounded in neither direction
        _synthetic(tmp_path, "pf-maddpg", s, 110.0, 195 if s == 0 else 50)
        _synthetic(tmp_path, "maddpg", s, 100.0, 195 if s == 0 else 100)
    assert main(["compare", "--from", str(tmp_path), "--out", str(tmp_path / "rep"), "--json", "--no-figures"]) == 0
    t1 = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]["table1"]["maddpg"]
    assert t1["converged_seeds"] == [2, 2] and t1["convergence_gain"] is None and t1["convergence_gain_ci"] is None
    assert "| n/a (converged: 2/3 and 2/3 seeds) |" in (tmp_path / "rep" / "report.md").read_text()


def _run(algo: str, seed: int, training: np.ndarray, greedy: np.ndarray | None = None, warmup: int = 0):
    """A RunResult of 4 UAVs from a training curve [T] and a greedy curve [K, W] evaluated every 10 episodes."""
    from pfdrl_cli.analysis.grid import RunResult

    T = len(training)
    cell = Cell("paper-30", "paper-30", None, None, algo, None, seed, T, "cpu")
    return RunResult(cell=cell, path=Path(f"{algo}/s{seed}/results.json"), returns=np.repeat(training[:, None], 4, 1),
                     avg_rate_bps=np.full(T, 1e7), energy_j=np.ones((T, 4)), violations=np.zeros((T, 4), int),
                     wall_s=1.0, alpha_trace=None, warmup_episodes=warmup,
                     eval_episode=None if greedy is None else np.arange(0, T, 10),
                     eval_return=None if greedy is None else np.repeat(greedy[:, :, None], 4, 2))


def test_the_greedy_curve_is_the_headline_and_the_training_returns_are_labelled_columns():
    from pfdrl_cli.analysis.report import build_report, render_markdown

    rng = np.random.default_rng(0)
    episodes = np.arange(0, 200, 10)
    runs = []
    for s in range(3):
        training = 150.0 + rng.normal(0, 5.0, 200)  # exploration noise hides the learning
        for algo, t_step, level in (("maddpg", 100, 170.0), ("pf-maddpg", 50, 187.0)):
            worlds = np.where(episodes < t_step, 140.0, level)[:, None] + np.array([-1.0, 1.0])  # [20, 2 worlds]
            runs.append(_run(algo, s, training + (algo == "pf-maddpg"), worlds, warmup=5))
    sc = build_report(runs)["scenarios"]["paper-30"]
    assert sc["curve"] == "greedy"
    pf, base = sc["algorithms"]["pf-maddpg"], sc["algorithms"]["maddpg"]
    assert pf["final_return"]["mean"] == pytest.approx(187.0) and base["convergence_per_seed"] == [100] * 3
    assert pf["iqm"]["value"] == pytest.approx(187.0) and pf["iqm"]["scores_per_seed"] == 2 * 2  # 2 points x 2 worlds
    assert pf["curve_blocks"]["episode"] == episodes.tolist()
    t1 = sc["table1"]["maddpg"]
    assert t1["return_gain"] == pytest.approx(187 / 170 - 1) and t1["convergence_gain"] == pytest.approx(100 / 50 - 1)
    assert t1["convergence_gain_bound"] is None
    # the training-return versions, one label lower
    assert pf["training"]["final_return"]["mean"] == pytest.approx(base["training"]["final_return"]["mean"] + 1)
    assert t1["training"]["return_gain"] == pytest.approx(pf["training"]["final_return"]["mean"]
                                                          / base["training"]["final_return"]["mean"] - 1)
    assert t1["training"]["convergence_gain"] is None  # noise around 150: no learning range to time
    md = render_markdown(build_report(runs))
    assert "Curve: greedy evaluation" in md and "| training return (95% CI) | training T_conv (converged) |" in md
    assert "| training return gain [95% CI] | training convergence-rate gain [95% CI] |" in md
    # one run without a greedy curve: every algorithm of the scenario is compared on training returns
    runs[0] = _run("maddpg", 0, runs[0].curve, None, warmup=5)
    sc = build_report(runs)["scenarios"]["paper-30"]
    assert sc["curve"] == "training" and sc["algorithms"]["maddpg"]["training"] is None
    assert sc["table1"]["maddpg"]["training"] is None
    training_return = pf["training"]["final_return"]["mean"]
    assert sc["algorithms"]["pf-maddpg"]["final_return"]["mean"] == pytest.approx(training_return)


def test_a_results_file_gives_its_runs_warmup_and_t_conv_starts_after_it(tmp_path: Path, capsys):
    sc = {"episode_slots": 200}
    cases = ({"scenario": sc}, 5), ({"scenario": sc, "learner": {"warmup_steps": 2000}}, 10), \
        ({"scenario": sc, "num_envs": 2}, 10), ({}, 0)  # a file without its scenario: no known warm-up
    for i, (extra, want) in enumerate(cases):
        cell = Cell("paper-30", "paper-30", None, None, "maddpg", None, 0, 200, "cpu")
        d = tmp_path / "files" / str(i)
        d.mkdir(parents=True)
        eps = [{"episode": t, "return": [0.0] * 4, "avg_rate_bps": 1e7, "energy_j": [1.0] * 4, "violations": [0] * 4}
               for t in range(200)]
        assert read_results(write_results(d, cell, eps, 1.0, extra)).warmup_episodes == want
    # the cpu preset's warm-up on paper-30: episodes 0-4 at the random level, the policy at 50 until 150, then 100
    for algo in ("maddpg", "pf-maddpg"):
        cell = Cell("paper-30", "paper-30", None, None, algo, None, 0, 200, "cpu")
        d = cell.run_dir(tmp_path / "cmp")
        d.mkdir(parents=True)
        curve = np.where(np.arange(200) < 150, 50.0, 100.0)
        curve[:5] = 10.0
        eps = [{"episode": t, "return": [curve[t]] * 4, "avg_rate_bps": 1e7, "energy_j": [1.0] * 4,
                "violations": [0] * 4} for t in range(200)]
        write_results(d, cell, eps, 1.0, {"scenario": sc})
    assert main(["compare", "--from", str(tmp_path / "cmp"), "--json", "--no-figures"]) == 0
    st = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]["algorithms"]["maddpg"]
    assert st["warmup_episodes"] == [5] and st["curve"] == "training"
    assert st["convergence_per_seed"] == [155]  # windows from episode 5: [145, 155) still holds 50s


def test_a_results_file_with_a_greedy_curve_headlines_it(tmp_path: Path, capsys):
    from pfdrl_cli.errors import DataError

    episodes = list(range(0, 200, 10))
    for algo, level in (("maddpg", 150.0), ("pf-maddpg", 165.0)):
        cell = Cell("paper-30", "paper-30", None, None, algo, None, 0, 200, "cpu")
        d = cell.run_dir(tmp_path / "cmp")
        d.mkdir(parents=True)
        greedy = [[[level if e >= 50 else 100.0] * 4] * 3 for e in episodes]  # [20 evaluations, 3 worlds, 4 UAVs]
        eps = [{"episode": t, "return": [120.0] * 4, "avg_rate_bps": 1e7, "energy_j": [1.0] * 4,
                "violations": [0] * 4} for t in range(200)]
        write_results(d, cell, eps, 1.0, {"eval_episode": episodes, "eval_return": greedy})
    assert main(["compare", "--from", str(tmp_path / "cmp"), "--json", "--no-figures"]) == 0
    sc = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]
    assert sc["curve"] == "greedy" and sc["table1"]["maddpg"]["return_gain"] == pytest.approx(0.1)
    assert sc["algorithms"]["maddpg"]["convergence_per_seed"] == [50]
    assert sc["algorithms"]["maddpg"]["training"]["final_return"]["mean"] == pytest.approx(120.0)
    bad = json.loads((d / "results.json").read_text())
    bad["eval_return"] = [row[:, :2].tolist() for row in np.asarray(bad["eval_return"])]  # 2 UAVs of 4
    (d / "results.json").write_text(json.dumps(bad))
    with pytest.raises(DataError, match=r"eval_return has shape \(20, 3, 2\)"):
        read_results(d / "results.json")


def test_committed_results_rebuild_with_their_committed_return_gains(tmp_path: Path, capsys):
    # docs/results/default-45 was written by pfdrl 0.1 (no learner config, no greedy curve); the
    # return gains and their intervals do not depend on the convergence definition
    root = Path(__file__).resolve().parents[1] / "docs" / "results"
    committed = json.loads((root / "report-default-45" / "report.json").read_text())["scenarios"]["paper-45"]
    assert main(["compare", "--from", str(root / "default-45"), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    sc = json.loads(capsys.readouterr().out)["scenarios"]["paper-45"]
    assert sc["curve"] == "training" and {w for st in sc["algorithms"].values() for w in st["warmup_episodes"]} == {5}
    for base in ("maddpg", "f-maddpg"):
        for key in ("return_gain", "return_gain_ci", "probability_of_improvement"):
            assert sc["table1"][base][key] == pytest.approx(committed["table1"][base][key], rel=1e-12)
    for label, st in sc["algorithms"].items():
        assert st["final_return"] == pytest.approx(committed["algorithms"][label]["final_return"], rel=1e-12)


def test_alpha_sweep_counts_the_default_pf_run_as_alpha_07_and_local_gains_are_per_uav(tmp_path: Path, capsys):
    for s in range(3):
        _synthetic(tmp_path, "maddpg", s, 100.0, 150, local_share=[1.0, 1.0, 1.0, 1.0])
        _synthetic(tmp_path, "pf-maddpg", s, 110.0, 70, local_share=[1.2, 1.0, 0.9, 0.9])  # the default alpha
        _synthetic(tmp_path, "pf-maddpg", s, 105.0, 90, alpha=0.3)  # a sweep point without logged slots
    assert main(["compare", "--from", str(tmp_path), "--json", "--no-figures"]) == 0
    sc = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]
    assert {a: v["label"] for a, v in sc["alpha_sweep"].items()} == {"0.3": "pf-maddpg-a0.3", "0.7": "pf-maddpg"}
    assert sc["vs_maddpg"]["pf-maddpg-a0.3"]["return_gain"] == pytest.approx(0.05)
    assert sc["table1"]["maddpg"]["per_uav_local_return_gain"] == pytest.approx([0.32, 0.10, -0.01, -0.01])
    assert sc["vs_maddpg"]["pf-maddpg-a0.3"]["per_uav_local_return_gain"] is None  # no local return there
    assert sc["table1"]["maddpg"]["return_gain"] == pytest.approx(0.10)


def test_bad_compare_values_exit_2(tmp_path: Path, capsys):
    for args, needle in ((["--users", "30,x"], "'x' is not an integer"), (["--alphas", "0.5,1.5"], "--alphas"),
                         (["--algos", "maddpg,dqn"], "unknown algorithm 'dqn'"), (["--backend", "spark"], "--backend"),
                         (["--from", str(tmp_path / "none")], "no such file"),
                         (["--learner", "gama=0.9"], "'gama' is not a learner option"),
                         (["--learner", "algo=maddpg"], "'algo' is set by its own flag"),
                         (["--learner", "gamma"], "is not KEY=VALUE"),
                         (["--learner", "gamma=high"], "--learner gamma: 'high' is not a number"),
                         (["--learner", "gamma=1.5"], "--learner gamma must be in [0, 1]"),
                         (["--learner", "obs_encoding=pixels"], "--learner obs_encoding must be one of raw, ego"),
                         (["--device", "tpu"], "--device: 'tpu' is not cpu or cuda")):
        assert main(["compare", *args, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1


def test_ray_tasks_on_a_gpu_ask_for_one_and_run_on_the_one_they_get() -> None:
    # Without a GPU request Ray hides every GPU from a task, and inside the task the GPU Ray gave
    # it is cuda:0 whatever its index on the driver's machine (no Ray or GPU needed to check this).
    from pfdrl_cli.analysis.runner import Task, ray_placement

    def task(**learner: object) -> Task:
        return Task(cells=(), out="o", resume=False, threads=1, command="", num_envs=1, record="all",
                    checkpoint_every=0, learner=tuple(sorted({"gamma": 0.9, **learner}.items())))

    cpu = [task(), task()]
    assert ray_placement(cpu) == ({"num_cpus": 1}, cpu)
    options, placed = ray_placement([task(device="cuda:3"), task(device="cuda:3")])
    assert options == {"num_cpus": 1, "num_gpus": 1}
    assert [dict(t.learner) for t in placed] == [{"device": "cuda", "gamma": 0.9}] * 2


@pytest.mark.slow
def test_tiny_compare_on_a_local_ray_instance(tmp_path: Path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert main([*TINY, "--backend", "ray", "--jobs", "2", "--out", str(out), "--json", "--no-figures"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["scenarios"]["smoke"]["algorithms"]) == {"maddpg", "f-maddpg", "pf-maddpg"}
    assert len(list(out.rglob("results.json"))) == 6


def test_learner_options_reach_every_run_and_an_out_keeps_its_options(tmp_path: Path, capsys):
    out = tmp_path / "cmp"
    base = [*TINY[:-1], "maddpg", "--seeds", "1", "--jobs", "1", "--no-figures", "--out", str(out)]
    assert main([*base, "--learner", "gamma=0.9", "--learner", "hidden=8,8", "--json"]) == 0
    capsys.readouterr()
    from pfdrl_cli.record import open_log

    cfg = open_log(out / "smoke" / "maddpg" / "s0").metadata["config"]["learner"]
    assert cfg["gamma"] == 0.9 and list(cfg["hidden"]) == [8, 8] and cfg["algo"] == "maddpg"
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert main([*base, "--learner", "gamma=0.8"]) == 2  # different options into the same --out
    err = capsys.readouterr().err
    assert "use another --out" in err and len(err.strip().splitlines()) == 1
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before  # nothing touched
    # an --out made by pfdrl < 0.2 (no preset_values) with --preset paper, which meant the cadence only
    options = json.loads((out / "compare-options.json").read_text())
    old = {k: v for k, v in options.items() if k != "preset_values"}
    (out / "compare-options.json").write_text(json.dumps({**old, "preset": "paper"}))
    assert main([*base, "--preset", "paper", "--learner", "gamma=0.9", "--learner", "hidden=8,8"]) == 2
    assert "now Algorithm 1 as written; use another --out" in capsys.readouterr().err
    (out / "compare-options.json").write_text(json.dumps(old))  # another preset of pfdrl < 0.2: goes on
    assert main([*base, "--learner", "gamma=0.9", "--learner", "hidden=8,8", "--json"]) == 0
    capsys.readouterr()
    (out / "compare-options.json").unlink()  # runs of unknown options (an older pfdrl) are not mixed in either
    open(out / "smoke" / "maddpg" / "s0" / "resume.safetensors", "ab").close()
    assert main([*base, "--learner", "gamma=0.9", "--learner", "hidden=8,8"]) == 2
    assert "holds runs but no compare-options.json" in capsys.readouterr().err


@pytest.mark.slow
def test_sigterm_stops_compare_at_checkpoints_and_a_rerun_resumes_exactly(tmp_path: Path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "pfdrl_cli.cli", "compare", "--scenario", "smoke", "--preset", "smoke",
           "--seeds", "2", "--episodes", "300", "--checkpoint-every", "0", "--algos", "maddpg,pf-maddpg",
           "--jobs", "2", "--record", "summary", "--no-figures"]
    out, ref = tmp_path / "cmp", tmp_path / "ref"
    proc = subprocess.Popen([*cmd, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    runs = [out / "smoke" / a / f"s{s}" for a in ("maddpg", "pf-maddpg") for s in (0, 1)]

    def episodes(r: Path) -> int:
        from pfdrl_cli.errors import PfdrlError
        from pfdrl_cli.record import open_log

        try:
            return len(open_log(r).episodes())
        except PfdrlError:  # not created yet, or nothing readable in it yet
            return 0

    deadline = time.time() + 180  # every run has logged an episode (not a fixed sleep: the cores are shared)
    while not all(episodes(r) >= 1 for r in runs):
        assert proc.poll() is None, proc.stderr.read().decode()[-500:] if proc.stderr else ""
        assert time.time() < deadline, "the runs logged no episode in 180 s"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err.decode()
    lines = err.decode().strip().splitlines()
    # the plain progress lines (stderr is not a terminal), then one line saying how to resume
    assert "re-run the same command to resume" in lines[-1] and "Traceback" not in err.decode()
    assert all(x.startswith("pfdrl compare: episode ") for x in lines[:-1])
    for r in runs:  # every run stopped at an episode boundary with a checkpoint, none reported finished
        summary = json.loads((r / "summary.json").read_text())
        assert summary["status"] == "interrupted" and 0 < summary["episodes_done"] < 300
        assert (r / "resume.safetensors").is_file() and not (r / "results.json").exists()
    from pfdrl_cli.analysis.grid import expand_grid
    from pfdrl_cli.analysis.runner import plan_tasks

    cells = expand_grid(scenarios=[("smoke", "smoke", None, None)], algos=["maddpg", "pf-maddpg"], seeds=[0, 1],
                        alphas=None, episodes=300, preset="smoke")
    tasks, done = plan_tasks(cells, out, batch_runs=True, jobs=2, command="", num_envs=1, record="summary",
                             checkpoint_every=0, personalize=None)
    assert not done and all(t.resume for t in tasks)  # each cell's two seeds resume as one batched learner
    assert sorted(len(t.cells) for t in tasks) == [2, 2]
    assert subprocess.run([*cmd, "--out", str(out)], capture_output=True, timeout=300).returncode == 0
    assert subprocess.run([*cmd, "--out", str(ref)], capture_output=True, timeout=300).returncode == 0
    for r in runs:  # resumed runs equal uninterrupted ones
        a = read_results(r / "results.json")
        b = read_results(ref / r.relative_to(out) / "results.json")
        assert a.returns.shape == (300, 2) and np.array_equal(a.returns, b.returns)


_WORKER_MEMORY_SCRIPT = """
import gc, sys, weakref
from pathlib import Path
gc.disable()  # only what the worker itself frees counts
from pfdrl_cli.analysis.grid import Cell
from pfdrl_cli.analysis.runner import Task, run_task
from pfdrl_cli.learn import StackedMaddpg
learners = []
init = StackedMaddpg.__init__
def tracked(self, *a, **k):
    init(self, *a, **k)
    learners.append(weakref.ref(self))
StackedMaddpg.__init__ = tracked
out = Path(sys.argv[1])
alive = []
for algo in ("maddpg", "pf-maddpg"):
    cell = Cell("smoke", "smoke", None, None, algo, None, 0, 2, "smoke")
    rows = run_task(Task(cells=(cell,), out=str(out), resume=False, threads=1, command="", num_envs=1,
                         record="summary", checkpoint_every=0))
    assert rows[0]["status"] == "done", rows
    alive.append(sum(r() is not None for r in learners))
print(alive)
"""


def test_a_worker_frees_each_tasks_learner_before_the_next_task(tmp_path: Path):
    """A compare worker runs tasks one after another; a learner (replay buffers included) still
    alive when the next task allocates its own doubles the peak RSS. The first learner of a fresh
    process is caught in a reference cycle by torch's lazy torch._dynamo import, so this runs in a
    new interpreter, with automatic garbage collection off."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _WORKER_MEMORY_SCRIPT, str(tmp_path)], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[0, 0]"


@pytest.mark.parametrize("scenario, users", [("paper-45", 45), ("iid-30", 30), ("iid-45", 45), ("moving-45", None),
                                             ("hetero-30", None), ("iid-30x", None)])
def test_the_papers_table1_column_is_set_against_the_papers_setup_only(scenario, users):
    """paper-N and iid-N ("M randomly distributed ground users") are the paper's section IV set-up;
    another geometry with the same user count is not what the paper's Table 1 measured."""
    from pfdrl_cli.analysis.grid import RunResult
    from pfdrl_cli.analysis.report import results_users

    cell = Cell(scenario, scenario, None, None, "maddpg", None, 0, 10, "cpu")
    run = RunResult(cell=cell, path=Path("r.json"), returns=np.zeros((10, 4)), avg_rate_bps=np.zeros(10),
                    energy_j=np.zeros((10, 4)), violations=np.zeros((10, 4), int), wall_s=1.0, alpha_trace=None)
    assert results_users({"maddpg": [run]}) == users
