"""The study's measures in `pfdrl compare`: the aggregation-period sweep (return against federated
bytes), each scenario's context (nearest heuristic, upper bound, headroom) and the gains across
scenarios."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pfdrl_cli.analysis.grid import Cell, expand_grid, read_results, write_results
from pfdrl_cli.analysis.headroom import baseline_returns, upper_bound
from pfdrl_cli.cli import main
from pfdrl_cli.errors import DataError
from pfdrl_cli.learn.algos import ALGORITHMS
from pfdrl_cli.sim import load_scenario

SWEEP = ["compare", "--scenario", "smoke", "--preset", "smoke", "--seeds", "2", "--episodes", "8",
         "--checkpoint-every", "0", "--record", "summary", "--no-figures", "--jobs", "1"]


def test_the_registry_says_which_algorithms_communicate_as_their_rules_do():
    for a in ALGORITHMS.values():
        assert a.federated == a.rule().federated, a.name
    assert not ALGORITHMS["maddpg"].federated


def test_aggregation_periods_multiply_only_the_federated_algorithms():
    cells = expand_grid(scenarios=[("smoke", "smoke", None, None)], algos=["maddpg", "f-maddpg", "pf-maddpg"],
                        seeds=[0], alphas=[0.5], episodes=4, preset="smoke", aggregate_every=[1, 8])
    assert sorted(c.label for c in cells) == ["f-maddpg-agg1", "f-maddpg-agg8", "maddpg", "pf-maddpg-a0.5-agg1",
                                              "pf-maddpg-a0.5-agg8"]
    # a sweep value is part of what a batched learner must share
    a, b = (c for c in cells if c.algo == "f-maddpg")
    assert a.group_key() != b.group_key()
    # results written before the field existed read as "the learner's own period"
    assert Cell("smoke", "smoke", None, None, "maddpg", None, 0, 4, "smoke").aggregate_every is None


def _bytes_and_rounds(run_dir: Path) -> tuple[int, int, int]:
    """(federated bytes from results.json, update rounds and aggregations from the log's train rows)."""
    from pfdrl_cli.record import open_log

    res = read_results(run_dir / "results.json")
    rows = open_log(run_dir).train_metrics()
    assert res.comm_total_bytes is not None and res.learner is not None
    rounds = int(round(sum(r["updates"] for r in rows) / res.learner["updates_per_step"]))
    return int(res.comm_total_bytes), rounds, res.aggregate_every or 0


def test_a_period_sweep_trains_each_period_and_counts_its_bytes(tmp_path: Path, capsys):
    out = tmp_path / "cmp"
    assert main([*SWEEP, "--algos", "maddpg,f-maddpg", "--aggregate-every", "1,3", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sc = report["scenarios"]["smoke"]
    assert set(sc["algorithms"]) == {"maddpg", "f-maddpg-agg1", "f-maddpg-agg3"}
    per_agg = {}
    for label, period in (("f-maddpg-agg1", 1), ("f-maddpg-agg3", 3)):
        for seed in (0, 1):
            total, rounds, recorded = _bytes_and_rounds(out / "smoke" / label / f"s{seed}")
            assert recorded == period  # the run's own learner config says which period it trained with
            assert rounds > 3
            aggregations = rounds // period  # every period-th round aggregates (Algorithm 1)
            per_agg.setdefault("unit", total / aggregations)
            assert total == aggregations * per_agg["unit"]  # the same bytes per aggregation at every period
    # per aggregation every agent uploads and downloads its actor and critic in float32: by hand,
    # two-hidden-layer MLPs o_n -> 2 (actor) and (s, a_1..a_N) -> 1 (critic), weights and biases
    from pfdrl_cli.learn import LearnerConfig
    from pfdrl_cli.sim import UavMecEnv

    sc_obj = load_scenario("smoke")
    env, (h1, h2) = UavMecEnv(sc_obj, num_envs=1, seed=0), LearnerConfig.from_preset("smoke").hidden
    N = sc_obj.num_uavs

    def mlp(n_in: int, n_out: int) -> int:
        return (n_in + 1) * h1 + (h1 + 1) * h2 + (h2 + 1) * n_out

    assert per_agg["unit"] == 2 * N * 4 * (mlp(env.obs_dim, 2) + mlp(env.state_dim + 2 * N, 1))
    comm = sc["communication"]["groups"]
    assert comm["maddpg"]["comm_bytes"] == 0
    assert comm["f-maddpg-agg1"]["comm_bytes"] > 2.5 * comm["f-maddpg-agg3"]["comm_bytes"] > 0
    assert comm["f-maddpg-agg3"]["aggregate_every"] == 3
    md = (out / "report.md").read_text()
    assert "Return against communication" in md and "| f-maddpg-agg3 | 3 |" in md
    # nearest is what `pfdrl evaluate --policy nearest` scores on its default worlds, the greedy
    # curve's worlds
    assert main(["evaluate", "--policy", "nearest", "--scenario", "smoke", "--record", "summary",
                 "--out", str(tmp_path / "near"), "--json"]) == 0
    assert sc["context"]["nearest"] == pytest.approx(json.loads(capsys.readouterr().out)["mean_return"], rel=1e-12)
    # the period sweep is not an alpha sweep
    assert sc["alpha_sweep"] == {}


def test_period_sweep_usage_errors_exit_2(tmp_path: Path, capsys):
    for args, needle in ((["--aggregate-every", "0"], "--aggregate-every: 0 must be >= 1"),
                         (["--aggregate-every", "2,x"], "'x' is not an integer"),
                         (["--algos", "maddpg", "--aggregate-every", "2"], "none of --algos (maddpg) aggregates"),
                         (["--aggregate-every", "2", "--learner", "aggregate_every=4"], "give one"),
                         (["--aggregate-every", "2", "--alphas", "0.5"], "one axis at a time")):
        assert main([*SWEEP, *args, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def het_sweep(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("het") / "cmp"
    assert main([*SWEEP, "--algos", "maddpg,f-maddpg,pf-maddpg", "--heterogeneity", "0,1", "--out", str(out),
                 "--json"]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_each_scenario_is_set_against_nearest_and_its_bound_on_the_evaluation_worlds(het_sweep):
    out, report = het_sweep
    for label, h in (("smoke-h0", 0.0), ("smoke-h1", 1.0)):
        s = report["scenarios"][label]
        ctx = s["context"]
        sc = load_scenario("smoke", heterogeneity=h)
        # the same worlds the greedy curve plays: the standard evaluation worlds
        nearest = float(baseline_returns(sc, "nearest", ctx["worlds"]).mean())
        assert ctx["heterogeneity"] == h and ctx["nearest"] == pytest.approx(nearest, rel=1e-12)
        assert ctx["upper_bound"] == upper_bound(sc) and ctx["headroom"] == pytest.approx(1 - nearest / upper_bound(sc))
        # the gain over nearest of each algorithm, from its seeds' greedy average returns
        for algo, v in s["vs_nearest"].items():
            per_seed = np.array(s["algorithms"][algo]["final_return_per_seed"])
            assert v["return_gain"] == pytest.approx((per_seed.mean() - nearest) / abs(nearest))
            assert v["return_gain_ci"][0] <= v["return_gain"] <= v["return_gain_ci"][1]
            assert v["seeds_above"] == int((per_seed > nearest).sum())


def test_the_study_rows_carry_each_scenarios_table1_gains_and_draw_the_figures(het_sweep, tmp_path: Path, capsys):
    out, report = het_sweep
    rows = {r["scenario"]: r for r in report["study"]}
    assert set(rows) == {"smoke-h0", "smoke-h1"}
    for label, row in rows.items():
        s = report["scenarios"][label]
        assert row["heterogeneity"] == s["context"]["heterogeneity"] and row["base"] == "smoke"
        assert row["vs"]["maddpg"]["return_gain"] == s["table1"]["maddpg"]["return_gain"]
        assert row["vs"]["f-maddpg"]["return_gain_ci"] == s["table1"]["f-maddpg"]["return_gain_ci"]
    md = (out / "report.md").read_text()
    assert "## Across scenarios" in md and "| smoke-h1 (pf-maddpg) | 1 |" in md
    pytest.importorskip("matplotlib")
    rebuilt = tmp_path / "fig"
    assert main(["compare", "--from", str(out), "--out", str(rebuilt)]) == 0
    capsys.readouterr()
    assert {"fig_study_heterogeneity.png", "fig_study_headroom.png"} <= {p.name for p in rebuilt.glob("*.png")}


def test_results_without_a_scenario_have_no_context_and_no_study(tmp_path: Path, capsys):
    """Results files without a scenario or bytes (written by hand, or by pfdrl 0.1) still build their report."""
    for algo in ("maddpg", "pf-maddpg"):
        for seed in (0, 1):
            _synthetic(tmp_path / "res", algo, seed, 100.0, None, comm=False)
    assert main(["compare", "--from", str(tmp_path / "res"), "--out", str(tmp_path / "rep"), "--json",
                 "--no-figures"]) == 0
    report = json.loads(capsys.readouterr().out)
    s = next(iter(report["scenarios"].values()))
    assert s["context"] is None and s["vs_nearest"] is None and s["communication"] == {}
    assert report["study"] == []


def _synthetic(root: Path, algo: str, seed: int, level: float, period: int | None, comm: bool = True) -> Path:
    """A results file of a flat greedy curve at `level` (16 worlds, 2 UAVs) for a cell of `period`,
    with bytes (`comm`) and without a scenario."""
    cell = Cell("smoke", "smoke", None, None, algo, None, seed, 20, "smoke", period)
    d = cell.run_dir(root)
    d.mkdir(parents=True)
    eps = [{"episode": t, "return": [level] * 2, "avg_rate_bps": 1e7, "energy_j": [1.0] * 2, "violations": [0] * 2}
           for t in range(20)]
    evals = [{"trained_episodes": k, "world": w, "return": [level + 0.01 * seed] * 2}
             for k in (0, 10, 20) for w in range(16)]
    extra = {"comm_bytes": [0 if algo == "maddpg" else 100 // (period or 1)] * 20} if comm else {}
    write_results(d, cell, eps, 1.0, extra, evaluations=evals)
    return d / "results.json"


def test_table1_of_a_period_sweep_sets_each_baseline_at_the_proposed_groups_period(tmp_path: Path, capsys):
    levels = {("maddpg", None): 100.0, ("f-maddpg", 4): 104.0, ("f-maddpg", 16): 90.0,
              ("pf-maddpg", 4): 110.0, ("pf-maddpg", 16): 95.0}
    for (algo, period), level in levels.items():
        for seed in (0, 1):
            _synthetic(tmp_path / "res", algo, seed, level, period)
    assert main(["compare", "--from", str(tmp_path / "res"), "--out", str(tmp_path / "rep"), "--json",
                 "--no-figures"]) == 0
    s = json.loads(capsys.readouterr().out)["scenarios"]["smoke"]
    # the smallest period's PF-MADDPG, against F-MADDPG at that period (never a string-ordered agg16)
    assert s["pf_label"] == "pf-maddpg-agg4"
    assert s["table1"]["maddpg"]["return_gain"] == pytest.approx(110.005 / 100.005 - 1)
    assert s["table1"]["f-maddpg"]["return_gain"] == pytest.approx(110.005 / 104.005 - 1)
    assert s["alpha_sweep"] == {}
    comm = s["communication"]["groups"]
    assert comm["maddpg"]["comm_bytes"] == 0 and comm["pf-maddpg-agg16"]["comm_bytes"] == 20 * (100 // 16)
    assert comm["f-maddpg-agg4"]["aggregate_every"] == 4
    # return against communication sets each PF-MADDPG period against F-MADDPG at the same period
    for period, pf, full in ((4, 110.005, 104.005), (16, 95.005, 90.005)):
        v = comm[f"pf-maddpg-agg{period}"]["vs_full_averaging"]
        assert v["baseline"] == f"f-maddpg-agg{period}" and v["return_gain"] == pytest.approx(pf / full - 1)
        assert v["return_gain_ci"][0] <= v["return_gain"] <= v["return_gain_ci"][1]
    assert all(comm[lb]["vs_full_averaging"] is None for lb in ("maddpg", "f-maddpg-agg4", "f-maddpg-agg16"))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| pf-maddpg-agg16 | 16 |" in md and md.count("gain over F-MADDPG at the same period") == 1


def test_a_results_file_without_the_period_field_reads_as_the_learners_own(tmp_path: Path):
    path = _synthetic(tmp_path, "f-maddpg", 0, 100.0, None)
    d = json.loads(path.read_text())
    del d["cell"]["aggregate_every"]
    path.write_text(json.dumps(d))
    res = read_results(path)
    assert res.cell.aggregate_every is None and res.cell.label == "f-maddpg" and res.aggregate_every is None
    for bad in ({"aggregate_every": 0}, {"aggregate_every": 2.5}):
        d["cell"].update(bad)
        path.write_text(json.dumps(d))
        with pytest.raises(DataError, match="not a pfdrl results file"):
            read_results(path)


def test_a_results_file_with_a_bad_scenario_is_refused_on_read(tmp_path: Path):
    path = _synthetic(tmp_path, "maddpg", 0, 100.0, None)
    d = json.loads(path.read_text())
    d["scenario"] = {**load_scenario("smoke").to_dict(), "num_users": -3}
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match="its scenario"):
        read_results(path)


def test_a_larger_episodes_trains_finished_cells_on_as_a_fresh_run_of_that_budget_would(tmp_path: Path, capsys):
    """`compare --episodes 8` into the --out of a 4-episode compare resumes each run from its
    last checkpoint: its training returns equal a fresh 8-episode run's."""
    base = ["compare", "--scenario", "smoke", "--preset", "smoke", "--algos", "pf-maddpg", "--seeds", "2",
            "--record", "summary", "--no-figures", "--jobs", "1", "--json"]
    assert main([*base, "--episodes", "4", "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--episodes", "8", "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--episodes", "8", "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    for seed in (0, 1):
        on, fresh = (read_results(tmp_path / x / "smoke" / "pf-maddpg" / f"s{seed}" / "results.json") for x in "ab")
        assert on.cell.episodes == 8 and len(on.returns) == 8
        np.testing.assert_array_equal(on.returns, fresh.returns)


@pytest.mark.parametrize(("folder", "scenario", "gain", "ci"), [
    ("room", "coverage-45", -0.009, (-0.021, 0.002)),
    ("room", "moving-45", 0.028, (0.026, 0.029)),
    ("room-gamma99", "coverage-45", 0.040, (0.033, 0.047)),
    ("room-gamma99-450", "coverage-45", 0.043, (0.036, 0.050)),
    ("room-probes/g97-moving-45", "moving-45", 0.004, (-0.020, 0.027)),
    ("room-probes/g99h20-coverage-45", "coverage-45", -0.085, (-0.120, -0.059)),
    ("room-probes/h128-moving-45", "moving-45", 0.026, (0.022, 0.029)),
    ("room-probes/g99e600-moving-45", "moving-45", -0.043, (-0.067, -0.021)),
    ("room-probes/e600-moving-45", "moving-45", 0.036, (0.028, 0.047)),
    ("room-probes/sd99-coverage-45", "coverage-45", -0.039, (-0.055, -0.023)),
    ("room-probes/sd99-moving-45", "moving-45", -0.247, (-0.295, -0.199)),
    ("room-probes/g98-coverage-45", "coverage-45", 0.060, (0.040, 0.079)),
    ("room-probes/g98-moving-45", "moving-45", -0.035, (-0.046, -0.019)),
    ("room-probes/g98-wide-45", "wide-45", 0.003, (0.001, 0.006)),
    ("room-probes/g90-moving-45", "moving-45", -0.041, (-0.046, -0.038)),
    ("room-probes/t95-moving-45", "moving-45", 0.036, (0.033, 0.039)),
    ("room-probes/t95e600-moving-45", "moving-45", 0.044, (0.039, 0.048)),
    ("room-probes/t95e900-moving-45", "moving-45", 0.019, (0.012, 0.028)),
    ("room-probes/t98-moving-45", "moving-45", 0.005, (-0.003, 0.014)),
    ("room-probes/t95-coverage-45", "coverage-45", -0.017, (-0.031, -0.002)),
    ("room-probes/t98-coverage-45", "coverage-45", 0.075, (0.072, 0.077)),
    ("room-probes/t95-wide-45", "wide-45", 0.018, (0.017, 0.019)),
    ("room-probes/t98e600-moving-45", "moving-45", 0.030, (0.026, 0.034)),
    ("room-probes/t98e600-coverage-45", "coverage-45", 0.076, (0.068, 0.083)),
    ("room-probes/t98e900-moving-45", "moving-45", 0.025, (0.022, 0.030)),
    ("room-probes/t98e900-coverage-45", "coverage-45", 0.002, (-0.110, 0.066)),
    ("room-probes/t95e600-coverage-45", "coverage-45", 0.005, (-0.003, 0.012)),
    ("room-probes/t95d600-moving-45", "moving-45", 0.042, (0.034, 0.050)),
    ("room-probes/t95d600e900-moving-45", "moving-45", 0.036, (0.030, 0.041)),
    ("room-probes/t98d600-coverage-45", "coverage-45", 0.072, (0.056, 0.085)),
    ("room-probes/t98d600e900-coverage-45", "coverage-45", 0.070, (0.065, 0.075)),
    ("study-wide", "wide-45", 0.016, (0.016, 0.017)),
    ("study-coverage", "coverage-45", -0.009, (-0.021, 0.002)),
])
def test_the_committed_room_results_give_docs_gains_over_nearest(tmp_path: Path, capsys, folder, scenario, gain, ci):
    """docs/results.md's "gain over nearest" figures, rebuilt from the committed results files."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / folder
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    v = json.loads(capsys.readouterr().out)["scenarios"][scenario]["vs_nearest"]["pf-maddpg"]
    assert round(v["return_gain"], 3) == gain and tuple(round(x, 3) for x in v["return_gain_ci"]) == ci


def test_the_committed_gamma_098_probes_give_docs_gain_over_full_averaging(tmp_path: Path, capsys):
    """docs/results.md: at gamma 0.98 on coverage-45 PF-MADDPG leads F-MADDPG by +23.4% [+19.3, +27.4]."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "room-probes"
    assert main(["compare", "--from", str(root / "g98-coverage-45"), "--from", str(root / "g98f-coverage-45"),
                 "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    v = json.loads(capsys.readouterr().out)["scenarios"]["coverage-45"]["table1"]["f-maddpg"]
    assert round(v["return_gain"], 3) == 0.234
    assert tuple(round(x, 3) for x in v["return_gain_ci"]) == (0.193, 0.274)


def test_the_committed_fig4_rerun_gives_docs_alpha_sweep(tmp_path: Path, capsys):
    """docs/results.md's Fig. 4 at the corrected alpha, rebuilt from its results files."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "fig4-every-update"
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    s = json.loads(capsys.readouterr().out)["scenarios"]["paper-30"]
    gains = {a: round(s["vs_maddpg"][fr["label"]]["return_gain"], 3) for a, fr in s["alpha_sweep"].items()}
    assert gains == {"0.3": 0.007, "0.5": 0.007, "0.7": 0.005, "0.9": 0.005}
    assert all(s["vs_maddpg"][fr["label"]]["return_gain_ci"][0] < 0 for fr in s["alpha_sweep"].values())
    assert s["algorithms"]["apf-maddpg"]["alpha_final"] == pytest.approx([1.0] * 4, abs=1e-3)


def test_the_committed_paper_preset_table1_gives_docs_numbers(tmp_path: Path, capsys):
    """docs/results.md's Table 1 of `--preset paper` on iid-30 / iid-45, rebuilt from its results
    files, with the paper's numbers alongside (the iid-N presets are the paper's set-up)."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "table1-paper-preset"
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    scenarios = json.loads(capsys.readouterr().out)["scenarios"]
    gains = {sc: {b: round(scenarios[sc]["table1"][b]["return_gain"], 3) for b in ("maddpg", "f-maddpg")}
             for sc in ("iid-30", "iid-45")}
    assert gains == {"iid-30": {"maddpg": -0.183, "f-maddpg": 1.233}, "iid-45": {"maddpg": 0.035, "f-maddpg": 1.216}}
    assert scenarios["iid-30"]["paper_table1"]["maddpg"]["return_gain"] == 0.145
    assert scenarios["iid-45"]["paper_table1"]["maddpg"]["return_gain"] == 0.143
    assert scenarios["iid-30"]["curve"] == scenarios["iid-45"]["curve"] == "greedy"


def test_the_committed_study_headline_gives_docs_gains(tmp_path: Path, capsys):
    """docs/results.md's headline part of the study (moving-45, five algorithms, 10 seeds)."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "study-headline"
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    s = json.loads(capsys.readouterr().out)["scenarios"]["moving-45"]
    gains = {b: round(s["table1"][b]["return_gain"], 3) for b in ("maddpg", "f-maddpg")}
    assert gains == {"maddpg": 0.117, "f-maddpg": 0.034}
    assert all(s["table1"][b]["return_gain_ci"][0] > 0 for b in ("maddpg", "f-maddpg"))
    vs_nearest = s["vs_nearest"]["pf-maddpg"]
    assert vs_nearest["seeds_above"] == 10 and round(vs_nearest["return_gain"], 3) == 0.030
    assert sorted(s["algorithms"]) == ["apf-maddpg", "f-maddpg", "fedprox-maddpg", "maddpg", "pf-maddpg"]


def test_the_committed_study_coverage_gives_docs_gains(tmp_path: Path, capsys):
    """docs/results.md's coverage part (coverage-45, five algorithms, 5 seeds): full averaging
    ahead of PF-MADDPG, both far ahead of MADDPG."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "study-coverage"
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    s = json.loads(capsys.readouterr().out)["scenarios"]["coverage-45"]
    gains = {b: (round(p["return_gain"], 3), tuple(round(x, 3) for x in p["return_gain_ci"]))
             for b, p in s["table1"].items()}
    assert gains == {"maddpg": (0.362, (0.212, 0.582)), "f-maddpg": (-0.023, (-0.037, -0.009))}
    assert s["vs_nearest"]["f-maddpg"]["seeds_above"] == 5 and s["vs_nearest"]["pf-maddpg"]["seeds_above"] == 2


def test_the_committed_study_comm_gives_docs_gains_at_each_period(tmp_path: Path, capsys):
    """docs/results.md's comm part: PF-MADDPG against F-MADDPG at each aggregation period, and the
    bytes each period costs (64 times fewer at period 64 than at period 1)."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results"
    assert main(["compare", "--from", str(root / "study-headline"), "--from", str(root / "study-comm"),
                 "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    groups = json.loads(capsys.readouterr().out)["scenarios"]["moving-45"]["communication"]["groups"]
    over_f = {lb: round(g["vs_full_averaging"]["return_gain"], 3) for lb, g in groups.items() if g["vs_full_averaging"]}
    assert over_f == {"pf-maddpg": 0.034, "pf-maddpg-agg4": 0.028, "pf-maddpg-agg16": 0.079, "pf-maddpg-agg64": 0.021}
    assert all(g["vs_full_averaging"]["return_gain_ci"][0] > 0 for g in groups.values() if g["vs_full_averaging"])
    # bytes count whole aggregations: every 64th of a run's update rounds at period 64
    assert groups["pf-maddpg"]["comm_bytes"] / groups["pf-maddpg-agg64"]["comm_bytes"] == pytest.approx(64, rel=0.01)
    assert groups["maddpg"]["comm_bytes"] == 0


def test_the_committed_study_hetero_gives_docs_gains_at_each_level(tmp_path: Path, capsys):
    """docs/results.md's hetero part: PF-MADDPG's gain over full averaging at every heterogeneity
    level of moving-45, and its lead over nearest at h = 1."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "study-hetero"
    assert main(["compare", "--from", str(root), "--out", str(tmp_path), "--json", "--no-figures"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = {r["heterogeneity"]: r for r in report["study"]}
    over_f = {h: round(r["vs"]["f-maddpg"]["return_gain"], 3) for h, r in rows.items()}
    assert over_f == {0.0: 0.043, 0.35: 0.026, 1.0: 0.04}
    assert all(r["vs"][b]["return_gain_ci"][0] > 0 for r in rows.values() for b in ("maddpg", "f-maddpg"))
    near = rows[1.0]["vs_nearest"]
    assert round(near["return_gain"], 3) == 0.051 and near["return_gain_ci"][0] > 0.035 and near["seeds_above"] == 5


def test_a_results_file_of_an_unknown_algorithm_is_refused_on_read(tmp_path: Path, capsys):
    path = _synthetic(tmp_path, "f-maddpg", 0, 100.0, 4)
    d = json.loads(path.read_text())
    d["cell"]["algo"] = "dqn"
    path.write_text(json.dumps(d))
    assert main(["compare", "--from", str(path), "--no-figures", "--out", str(tmp_path / "rep")]) == 1
    err = capsys.readouterr().err
    assert "cell.algo 'dqn' is not an algorithm" in err and len(err.strip().splitlines()) == 1
