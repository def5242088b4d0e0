"""`pfdrl export`: every CSV value is the shortest text that reads back to the logged value."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pfdrl_cli.analysis.export import csv_text
from pfdrl_cli.cli import main
from pfdrl_cli.record import open_log

F32_SLOT_FIELDS = ("reward", "rate_bps", "energy_flight_j", "energy_compute_j")


def _significant_digits(text: str) -> int:
    mantissa = re.sub(r"e[+-]?\d+$", "", text.lstrip("-")).replace(".", "").lstrip("0")
    return len(mantissa.rstrip("0")) or 1


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_csv_holds_the_logs_values_at_their_own_precision(tmp_path: Path, capsys):
    run, out = tmp_path / "run", tmp_path / "csv"
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "3", "--eval-every", "0",
                 "--out", str(run),
                 "--json"]) == 0
    capsys.readouterr()
    assert main(["export", str(run), "--format", "csv", "--out", str(out), "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert sorted(Path(p).name for p in files) == ["episodes.csv", "slots.csv", "train.csv"]
    log = open_log(run)
    N = log.scenario.num_uavs
    rows = _rows(out / "slots.csv")
    by_key = {(int(r["episode"]), int(r["t"]), int(r["uav"])): r for r in rows}
    assert len(by_key) == len(rows) == 3 * 20 * N
    for k in log.recorded_episodes():
        raw = log.steps(k, raw=True)  # positions as the logged uint32 decimetres, the rest float32
        for t in range(len(raw["t"])):
            for n in range(N):
                r = by_key[(k, t, n)]
                for axis, col in enumerate(("x_m", "y_m")):
                    d = int(raw["uav_xy"][t, n, axis])
                    assert r[col] == f"{d // 10}.{d % 10}", (r[col], d)
                for col, v in [("action_x", raw["action"][t, n, 0]), ("action_y", raw["action"][t, n, 1]),
                               *((f, raw[f][t, n]) for f in F32_SLOT_FIELDS)]:
                    text = r[col]
                    assert np.float32(text).tobytes() == np.float32(v).tobytes(), (col, text, v)
                    assert _significant_digits(text) <= 9, (col, text)  # float32 never needs more
                assert r["violations"] == str(int(raw["violations"][t, n]))
    episodes = log.episodes()
    ep_rows = _rows(out / "episodes.csv")
    assert len(ep_rows) == len(episodes) * N
    for r in ep_rows:
        ep = next(e for e in episodes if e["episode"] == int(r["episode"]))
        value = float(ep["return"][int(r["uav"])])  # float64 in the log: Python's shortest repr
        assert r["return"] == repr(value)
        assert r["local_return"] == repr(float(ep["local_return"][int(r["uav"])]))


def test_float32_text_is_numpys_shortest_round_trip():
    values = np.array([0.1, 1.7, 2.0, -0.0, 1e-45, 3.4028235e38, 123456.79, 0.3], dtype=np.float32)
    assert csv_text(values).tolist() == ["0.1", "1.7", "2.0", "-0.0", "1e-45", "3.4028235e+38", "123456.79", "0.3"]
    # 2**24 + 1 rounds to 2**24; numpy 2 writes it 1.6777216e+07, numpy 1.26 16777216.0: the same 8 digits
    (big,) = csv_text(np.array([16777217.0], dtype=np.float32)).tolist()
    assert float(big) == 2.0**24 and _significant_digits(big) == 8
    assert csv_text(np.array([np.inf, -np.inf, np.nan], dtype=np.float32)).tolist() == ["inf", "-inf", "nan"]
    # float64 keeps float64 digits
    assert csv_text(np.array([0.1 + 0.2, 1 / 3])).tolist() == ["0.30000000000000004", "0.3333333333333333"]
    assert csv_text(np.array([0, 2**64 - 1], dtype=np.uint64)).tolist() == ["0", "18446744073709551615"]


@given(st.floats(width=32, allow_nan=False))
def test_every_float32_reads_back_bit_for_bit_in_at_most_9_digits(x: float):
    v = np.float32(x)
    (text,) = csv_text(np.array([v])).tolist()
    assert np.float32(text).tobytes() == v.tobytes()
    assert text in ("inf", "-inf") or _significant_digits(text) <= 9


def test_decimetres_over_ten_print_with_exactly_one_decimal():
    """Every position a log can hold on a 200 km area, and a spread of larger ones up to uint32's
    maximum: the float64 nearest d / 10 prints as d / 10 written from the integer."""
    rng = np.random.default_rng(0)
    d = np.concatenate([np.arange(2_000_001, dtype=np.uint64),
                        rng.integers(0, 2**32, 200_000, dtype=np.uint64), np.array([2**32 - 1], dtype=np.uint64)])
    text = csv_text(d / 10)
    want = np.char.add(np.char.add((d // 10).astype(str), "."), (d % 10).astype(str))
    assert np.array_equal(text, want)
    assert "1.7000000000000002" == repr(17 * 0.1) and csv_text(np.array([17]) / 10).tolist() == ["1.7"]


def test_parquet_positions_are_the_decimetres_over_ten(tmp_path: Path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    run, out = tmp_path / "run", tmp_path / "pq"
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "1", "--eval-every", "0",
                 "--out", str(run),
                 "--json"]) == 0
    assert main(["export", str(run), "--format", "parquet", "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    slots = pq.read_table(out / "slots.parquet").to_pydict()
    log = open_log(run)
    raw = log.steps(log.recorded_episodes()[0], raw=True)
    assert slots["x_m"] == (raw["uav_xy"][..., 0].ravel().astype(np.float64) / 10).tolist()
    assert pq.read_table(out / "slots.parquet").schema.field("reward").type == "float"  # float32 kept
