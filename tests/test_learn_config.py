"""LearnerConfig: validation names the field, dict round trip, presets. (No torch needed.)"""

from __future__ import annotations

import dataclasses

import pytest

from pfdrl_cli.errors import UsageError
from pfdrl_cli.learn.config import HELP, PRESETS, LearnerConfig, stored_absent


def test_defaults_match_the_documented_values() -> None:
    c = LearnerConfig()
    assert (c.lr_actor, c.lr_critic, c.gamma, c.tau) == (1e-4, 1e-3, 0.95, 0.01)
    assert (c.batch_size, c.buffer_size, c.hidden, c.grad_clip) == (256, 100_000, (64, 64), 0.5)
    assert (c.alpha, c.rho, c.personalize, c.device) == (0.7, "uniform", "target-update", "cpu")


@pytest.mark.parametrize(("field", "value"), [
    ("alpha", 1.5), ("alpha", -0.1), ("gamma", 2.0), ("tau", 0.0), ("batch_size", 0), ("buffer_size", -1),
    ("algo", "ppo"), ("rho", "size"), ("personalize", "both"), ("hidden", (64, 0)), ("hidden", ()),
    ("update_every", 0), ("updates_per_step", 0), ("aggregate_every", 0), ("lr_actor", 0.0),
    ("batch_size", 2.5), ("warmup_steps", -1), ("alpha_init", 2.0), ("device", "tpu"), ("lr_critic", float("nan")),
    ("batch_size", True), ("target_mix", "sometimes"),
])
def test_bad_values_raise_one_line_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(UsageError) as e:
        LearnerConfig(**{field: value})  # type: ignore[arg-type]
    msg = str(e.value)
    assert field in msg and "\n" not in msg


def test_batch_must_fit_the_buffer() -> None:
    with pytest.raises(UsageError, match="batch_size"):
        LearnerConfig(batch_size=512, buffer_size=100)


def test_dict_round_trip_and_unknown_keys() -> None:
    c = LearnerConfig(algo="apf-maddpg", hidden=(32, 16), alpha=0.3, rho="buffer")
    d = c.to_dict()
    assert d["hidden"] == [32, 16]
    assert LearnerConfig.from_dict(d) == c
    with pytest.raises(UsageError, match="unknown learner option 'lr'"):
        LearnerConfig.from_dict({"lr": 1e-3})


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_are_valid(preset: str) -> None:
    c = LearnerConfig.from_preset(preset, algo="f-maddpg")
    assert c.algo == "f-maddpg"
    assert LearnerConfig.from_dict(c.to_dict()) == c


def test_paper_preset_is_algorithm_1_as_written() -> None:
    c = LearnerConfig.from_preset("paper")
    assert (c.update_every, c.updates_per_step, c.aggregate_every, c.batch_size) == (1, 1, 1, 256)
    # the paper's inputs, eq 7 unshaped, the penalty as the only constraint, one draw per agent, eq 11 alone
    assert (c.obs_encoding, c.shaping, c.shield, c.agent_init, c.actor_reg, c.n_step) == (
        "raw", "none", "off", "independent", 0.0, 1)
    assert (c.personalize, c.rho, c.alpha) == ("target-update", "uniform", 0.7)
    cadence = LearnerConfig.from_preset("paper-cadence")
    assert (cadence.update_every, cadence.updates_per_step, cadence.aggregate_every) == (1, 1, 1)
    assert (cadence.obs_encoding, cadence.shaping, cadence.shield) == ("ego", "hover", "map")  # cpu's choices
    assert LearnerConfig.from_preset("paper", shield="map").shield == "map"  # a flag still overrides it
    with pytest.raises(UsageError, match="preset"):
        LearnerConfig.from_preset("fast")


def test_noise_decays_linearly_per_episode() -> None:
    c = LearnerConfig(noise_std_start=0.4, noise_std_end=0.1, noise_decay_episodes=10)
    assert c.noise_std(0) == pytest.approx(0.4)
    assert c.noise_std(5) == pytest.approx(0.25)
    assert c.noise_std(10) == c.noise_std(1000) == pytest.approx(0.1)


def test_step_sizes_decay_linearly_per_episode_to_their_end_ratio() -> None:
    c = LearnerConfig(lr_decay_episodes=8, lr_end_ratio=0.2)
    assert c.lr_scale(0) == 1.0
    assert c.lr_scale(2) == pytest.approx(0.8)  # 1 - 2/8 * (1 - 0.2)
    assert c.lr_scale(4) == pytest.approx(0.6)
    assert c.lr_scale(8) == c.lr_scale(10_000) == 0.2  # exactly the end ratio, then constant
    assert [LearnerConfig().lr_scale(e) for e in (0, 300, 10_000)] == [1.0, 1.0, 1.0]  # off by default


@pytest.mark.parametrize(("options", "needle"), [
    ({"lr_decay_episodes": -1}, "lr_decay_episodes must be >= 0"),
    ({"lr_decay_episodes": 2.5}, "lr_decay_episodes must be an integer"),
    ({"lr_end_ratio": 1.5}, "lr_end_ratio must be in [0, 1]"),
    ({"lr_end_ratio": -0.1}, "lr_end_ratio must be in [0, 1]"),
])
def test_bad_step_size_schedules_are_refused_in_one_line(options: dict, needle: str) -> None:
    with pytest.raises(UsageError) as e:
        LearnerConfig(**options)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_config_module_does_not_import_torch() -> None:
    import subprocess
    import sys
    code = "import sys, pfdrl_cli.learn.config; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_every_field_declares_its_help_and_what_a_config_written_before_it_means() -> None:
    # a field added without `knob(..., absent=...)` fails here: without it, every stored run that
    # predates the field would resume or load with today's default instead of what it did
    for f in dataclasses.fields(LearnerConfig):
        assert {"help", "absent", "aliases"} <= set(f.metadata), f"LearnerConfig.{f.name} is not declared with knob()"
        assert HELP[f.name] == f.metadata["help"] and f.metadata["help"].strip()
        LearnerConfig(**{f.name: f.metadata["absent"]})  # a valid value of the field


def test_a_stored_config_takes_what_its_version_did_for_the_fields_it_lacks() -> None:
    first = {"algo": "maddpg", "alpha": 0.5}  # a config of pfdrl's first learner: none of the later fields
    c = LearnerConfig.from_stored(first)
    assert (c.algo, c.alpha) == ("maddpg", 0.5)
    assert (c.obs_encoding, c.agent_init, c.shaping, c.shield, c.n_step) == ("raw", "independent", "none", "off", 1)
    assert (c.actor_reg, c.noise_corr, c.prox_mu) == (0.0, 0.0, 0.0)
    # only the update after an aggregation took theta*_n; new configs personalise every target update
    assert (c.target_mix, LearnerConfig().target_mix) == ("aggregation", "every-update")
    assert set(stored_absent(first)) == {f.name for f in dataclasses.fields(LearnerConfig)} - set(first)
    assert LearnerConfig.from_stored(c.to_dict()) == c  # a complete config is read as it is
    assert LearnerConfig.from_dict(first).obs_encoding == "ego"  # a config file or flags: today's defaults


def test_personalize_values_of_older_versions_read_as_todays_names() -> None:
    assert LearnerConfig(personalize="target").personalize == "target-update"
    assert LearnerConfig(personalize="eval").personalize == "replace-local"
    assert LearnerConfig.from_stored({"personalize": "eval"}).to_dict()["personalize"] == "replace-local"
    with pytest.raises(UsageError, match="target-update, replace-local"):
        LearnerConfig(personalize="both")
