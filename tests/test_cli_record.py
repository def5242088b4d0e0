"""CLI: `pfdrl evaluate`, `pfdrl info`, `pfdrl replay` through `pfdrl_cli.cli.main`."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from pfdrl_cli.cli import main
from pfdrl_cli.record import open_log

# the evaluation most tests here start from: 5 nearest-policy episodes of smoke, 2 at a time, seed 4
NEAREST_SMOKE = ["evaluate", "--policy", "nearest", "--scenario", "smoke", "--episodes", "5", "--envs", "2",
                 "--seed", "4"]

def run_json(capsys, argv: list[str]) -> dict:
    code = main(argv)
    cap = capsys.readouterr()
    assert code == 0, cap.err
    return json.loads(cap.out)  # exactly one JSON document on stdout


def fails(capsys, argv: list[str], code: int, *needles: str) -> str:
    got = main(argv)
    cap = capsys.readouterr()
    assert got == code, (got, cap.err)
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pfdrl: error:"), cap.err
    assert "Traceback" not in cap.err and cap.out == ""
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture()
def run_dir(tmp_path, capsys) -> Path:
    out = tmp_path / "run"
    run_json(
        capsys,
        [*NEAREST_SMOKE, "--out", str(out), "--json"],
    )
    return out


def test_evaluate_json_matches_the_log(tmp_path, capsys):
    out = tmp_path / "ev"
    res = run_json(
        capsys,
        [*NEAREST_SMOKE, "--out", str(out), "--json"],
    )
    for key in (
        "mean_return",
        "avg_rate_bps",
        "per_uav_return",
        "energy_j",
        "violations",
        "episodes",
        "run_dir",
        "log",
    ):
        assert key in res
    assert res["episodes"] == 5 and len(res["per_uav_return"]) == 2 and res["run_dir"] == str(out)
    assert (out / "run.mcap").exists() and Path(res["log"]) == out / "run.mcap"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mean_return"] == res["mean_return"] and len(summary["episodes_detail"]) == 5
    log = open_log(out)
    eps = log.episodes()
    assert [e["episode"] for e in eps] == [0, 1, 2, 3, 4] and {e["phase"] for e in eps} == {"eval"}
    # the reported numbers are the means of the logged episodes
    assert res["mean_return"] == pytest.approx(np.mean([e["return"] for e in eps]))
    assert res["avg_rate_bps"] == pytest.approx(np.mean([e["avg_rate_bps"] for e in eps]))
    assert res["energy_j"] == pytest.approx(np.mean([sum(e["energy_j"]) for e in eps]))
    assert log.metadata["algo"] == "nearest" and log.metadata["seed"] == 4
    assert log.metadata["config"]["episodes"] == 5


def test_evaluate_is_deterministic_and_independent_of_envs(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PFDRL_DETERMINISTIC_WALLCLOCK", "1")
    args = [
        "evaluate",
        "--policy",
        "random",
        "--scenario",
        "smoke",
        "--episodes",
        "4",
        "--seed",
        "9",
        "--json",
    ]
    a = run_json(capsys, args + ["--out", str(tmp_path / "a")])
    b = run_json(capsys, args + ["--out", str(tmp_path / "b")])
    assert (tmp_path / "a" / "run.mcap").read_bytes() == (tmp_path / "b" / "run.mcap").read_bytes()
    c = run_json(
        capsys,
        [
            "evaluate",
            "--policy",
            "nearest",
            "--scenario",
            "smoke",
            "--episodes",
            "4",
            "--seed",
            "9",
            "--envs",
            "1",
            "--json",
            "--out",
            str(tmp_path / "c"),
        ],
    )
    d = run_json(
        capsys,
        [
            "evaluate",
            "--policy",
            "nearest",
            "--scenario",
            "smoke",
            "--episodes",
            "4",
            "--seed",
            "9",
            "--envs",
            "4",
            "--json",
            "--out",
            str(tmp_path / "d"),
        ],
    )
    assert a["mean_return"] == b["mean_return"]
    assert c["per_uav_return"] == d["per_uav_return"] and c["avg_rate_bps"] == d["avg_rate_bps"]


def test_evaluate_users_picks_the_paper_preset(tmp_path, capsys):
    res = run_json(
        capsys,
        [
            "evaluate",
            "--policy",
            "hover",
            "--users",
            "45",
            "--episodes",
            "1",
            "--record",
            "summary",
            "--out",
            str(tmp_path / "p45"),
            "--json",
        ],
    )
    assert res["scenario"] == "paper-45" and res["num_users"] == 45
    assert open_log(tmp_path / "p45").topic_counts.get("/pfdrl/step", 0) == 0


def test_evaluate_usage_errors(tmp_path, capsys, run_dir):
    fails(
        capsys,
        ["evaluate", "--policy", "nearest", "--scenario", "smoke", "--out", str(run_dir)],
        2,
        "already holds a run",
    )
    f = tmp_path / "afile"
    f.write_text("x")
    fails(capsys, ["evaluate", "--policy", "nearest", "--scenario", "smoke", "--out", str(f)], 2, "is a file")
    fails(capsys, ["evaluate", "--policy", "greedy", "--scenario", "smoke"], 2, "--policy")
    fails(
        capsys,
        [
            "evaluate",
            "--policy",
            "hover",
            "--scenario",
            "smoke",
            "--record",
            "every:x",
            "--out",
            str(tmp_path / "r"),
        ],
        2,
        "--record",
    )
    fails(
        capsys, ["evaluate", "--policy", "hover", "--scenario", "smoke", "--episodes", "0"], 2, "--episodes"
    )
    fails(capsys, ["evaluate", "--policy", "hover", "--scenario", "nope"], 2, "unknown scenario")
    fails(capsys, ["evaluate"], 2, "--policy")
    fails(capsys, ["evaluate", str(run_dir)], 1, "holds no checkpoint")  # a baseline run has no policy to load
    fails(capsys, ["evaluate", str(run_dir), "--policy", "hover"], 2, "not both")
    fails(capsys, ["evaluate", str(tmp_path / "missing")], 2, "no such file")
    fails(capsys, ["evaluate", "--policy", "hover", "--against", "random"], 2, "need a trained RUN")


def test_info_json(capsys, run_dir):
    d = run_json(capsys, ["info", str(run_dir), "--json"])
    assert d["episodes"] == 5 and d["steps"] == 5 * 20 and d["checkpoints"] == [] and d["truncated"] is False
    assert d["topics"] == {"/pfdrl/episode": 5, "/pfdrl/step": 100}
    assert d["algo"] == "nearest" and d["seed"] == 4
    one = run_json(capsys, ["info", str(run_dir / "run.mcap"), "--json"])
    assert one["topics"] == d["topics"]
    assert main(["info", str(run_dir)]) == 0
    assert "truncated" in capsys.readouterr().out


def test_info_on_truncated_file(tmp_path, capsys, run_dir):
    data = (run_dir / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    d = run_json(capsys, ["info", str(cut), "--json"])
    assert d["truncated"] is True and 0 < d["episodes"] <= 5
    assert main(["replay", str(cut), "--no-animate"]) == 0
    assert "cut short" in capsys.readouterr().err


def test_unreadable_inputs_give_one_clear_line(tmp_path, capsys):
    missing = tmp_path / "nothing.mcap"
    fails(capsys, ["info", str(missing)], 2, str(missing), "no such file")
    fails(capsys, ["replay", str(missing), "--verify"], 2, str(missing))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    fails(capsys, ["info", str(empty)], 1, str(empty), "empty")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    fails(capsys, ["info", str(garbage)], 1, str(garbage), "not an MCAP")
    text = tmp_path / "notes.txt"
    text.write_text("hello, not a log\n")
    fails(capsys, ["replay", str(text)], 1, str(text), "not an MCAP")
    magic_then_junk = tmp_path / "junk.mcap"
    magic_then_junk.write_bytes(b"\x89MCAP0\r\n" + b"\x07" * 300)
    fails(capsys, ["info", str(magic_then_junk)], 1, str(magic_then_junk))
    other = tmp_path / "other.mcap"  # a valid MCAP file that is not a pfdrl log
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("something", {"a": "b"})
        w.finish()
    fails(capsys, ["info", str(other)], 1, str(other), "not a pfdrl log")
    empty_dir = tmp_path / "emptydir"
    empty_dir.mkdir()
    fails(capsys, ["info", str(empty_dir)], 2, "no run.mcap")


def test_replay_static_frame(capsys, run_dir):
    assert main(["replay", str(run_dir), "--episode", "3", "--no-animate"]) == 0
    out = capsys.readouterr().out
    assert "episode 3" in out and "t= 20/20 rate" in out and "Mbit/s" in out
    assert "#" in out and "0" in out and "1" in out  # the obstacle and both UAVs are on the map
    fails(capsys, ["replay", str(run_dir), "--episode", "99"], 2, "no episode 99")
    fails(capsys, ["replay", str(run_dir), "--speed", "0"], 2, "--speed")


def test_replay_export_csv_and_png(tmp_path, capsys, run_dir):
    target = tmp_path / "ep1.csv"
    d = run_json(
        capsys, ["replay", str(run_dir), "--episode", "1", "--export", "csv", "--out", str(target), "--json"]
    )
    assert d["path"] == str(target)
    rows = list(csv.DictReader(target.open()))
    log = open_log(run_dir)
    st = log.steps(1)
    assert len(rows) == 20 and [int(r["t"]) for r in rows] == list(range(20))
    assert float(rows[5]["uav1_x_m"]) == pytest.approx(st["uav_xy"][5, 1, 0])
    assert np.float32(float(rows[7]["uav0_action_x"])) == st["action"][7, 0, 0]  # exact float32 round trip
    assert int(rows[9]["user3_served_by"]) == st["served"][9, 3]
    pytest.importorskip("matplotlib")
    png = tmp_path / "ep1.png"
    assert main(["replay", str(run_dir), "--episode", "1", "--export", "png", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in capsys.readouterr().out
    fails(capsys, ["replay", str(run_dir), "--export", "gif"], 2, "--export")
