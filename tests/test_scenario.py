"""Scenario presets, overrides and the loader's one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from pfdrl_cli.errors import UsageError
from pfdrl_cli.sim import load_scenario, preset_names, scenario_from_dict


def test_presets_exist_and_load():
    names = preset_names()
    for required in ("paper-30", "paper-45", "iid-30", "hetero-30", "hetero-45", "smoke"):
        assert required in names
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n


def test_paper_presets_match_section_iv():
    for name, m in (("paper-30", 30), ("paper-45", 45)):
        sc = load_scenario(name)
        assert (sc.num_uavs, sc.num_users, sc.area_m, sc.episode_slots) == (4, m, 200.0, 200)
        assert len(sc.obstacles) >= 3


def test_override_is_validated():
    assert load_scenario("paper-45", num_users=60).num_users == 60
    with pytest.raises(UsageError, match="num_users"):
        load_scenario("paper-45", num_users=0)
    with pytest.raises(UsageError, match="altitude_m"):
        load_scenario("paper-30", altitude_m=-5.0)
    with pytest.raises(UsageError, match="heterogeneity"):
        load_scenario("paper-30", heterogeneity=1.5)


def test_round_trip_through_dict():
    sc = load_scenario("hetero-45")
    assert scenario_from_dict(sc.to_dict()) == sc


def test_db_keys_convert_to_linear(tmp_path: Path):
    p = tmp_path / "s.toml"
    p.write_text('base = "paper-30"\nrho0_db = -40.0\nnoise_dbm = -90.0\n')
    sc = load_scenario(p)
    assert sc.rho0 == pytest.approx(1e-4)
    assert sc.noise_w == pytest.approx(1e-12)


BAD = [
    ("syntax", "num_users = = 3\n", "TOML syntax error"),
    ("unknown", "num_userz = 3\n", "key 'num_userz' is unknown"),
    ("type", 'num_users = "many"\n', "key 'num_users' must be an integer"),
    ("float count", "num_uavs = 2.5\n", "key 'num_uavs' must be an integer"),
    ("zero", "num_users = 0\n", "key 'num_users' must be > 0"),
    ("negative altitude", "altitude_m = -1.0\n", "key 'altitude_m' must be > 0"),
    ("negative penalty", "penalty = -1.0\n", "key 'penalty' must be >= 0"),
    ("bool", "num_users = true\n", "key 'num_users' must be an integer"),
    ("obstacle shape", "obstacles = [[1.0, 2.0]]\n", "obstacles[0]"),
    ("obstacle outside", "obstacles = [[500.0, 20.0, 5.0]]\n", "outside the area"),
    ("obstacle at a start", "obstacles = [[5.0, 5.0, 5.0]]\n", "UAV 0's start"),
    ("choice", 'reward_sharing = "selfish"\n', "key 'reward_sharing' must be one of team, local"),
    ("db conflict", "rho0 = 1e-5\nrho0_db = -50.0\n", "conflicts"),
    ("hotspot key", "[[hotspots]]\nx_m = 1.0\ny_m = 1.0\nsigma_m = 1.0\nweight = 1.0\nspeed_scale = 1.0\ncolor = 1\n",
     "unknown key 'color'"),
    ("hotspot speed", "[[hotspots]]\nx_m = 1.0\ny_m = 1.0\nsigma_m = 1.0\nweight = 1.0\nspeed_scale = 3.0\n",
     "speed_scale"),
    ("het without hotspots", "heterogeneity = 0.5\n", "needs at least one hotspot"),
]


@pytest.mark.parametrize("label,text,needle", BAD, ids=[b[0] for b in BAD])
def test_bad_files_give_one_clear_line_naming_key_and_file(tmp_path: Path, label, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(UsageError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert needle in msg
    assert str(p) in msg
    assert "\n" not in msg


def test_missing_and_unknown_and_directory(tmp_path: Path):
    with pytest.raises(UsageError, match="no such file"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(UsageError, match="unknown scenario 'paper-99'"):
        load_scenario("paper-99")
    d = tmp_path / "dir.toml"
    d.mkdir()
    with pytest.raises(UsageError, match="is a directory"):
        load_scenario(d)
