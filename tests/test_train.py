"""`pfdrl train`: run directory, determinism, resume, refusal, divergence and signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pfdrl_cli.cli import main
from pfdrl_cli.record import open_log

SMOKE = ["train", "--scenario", "smoke", "--preset", "smoke"]
FRESH = [*SMOKE, "--eval-every", "0"]  # a new run without greedy evaluations (test_greedy_eval.py has them)


def _train(capsys, *args: str) -> tuple[int, dict]:
    code = main([*(SMOKE if "--resume" in args else FRESH), *args, "--json"])
    out = capsys.readouterr().out
    return code, (json.loads(out) if code == 0 else {})


def _returns(run_dir: Path) -> np.ndarray:
    return np.array([ep["return"] for ep in open_log(run_dir).episodes()])


def test_train_writes_a_complete_run(tmp_path: Path, capsys):
    out = tmp_path / "run"
    code, res = _train(capsys, "--episodes", "6", "--checkpoint-every", "3", "--out", str(out))
    assert code == 0
    assert res["status"] == "finished" and res["episodes"] == 6 and res["last_checkpoint"] == "ep6"
    assert {"run.mcap", "summary.json", "resume.safetensors"} <= {p.name for p in out.iterdir()}
    log = open_log(out)
    assert [e["episode"] for e in log.episodes()] == list(range(6))
    assert log.checkpoint_names() == ["ep3", "ep6"]
    assert len(log.train_metrics()) == 6
    assert log.metadata["algo"] == "pf-maddpg" and int(log.metadata["seed"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["episodes_done"] == 6


def test_same_seed_same_curve_different_seed_differs(tmp_path: Path, capsys):
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        assert _train(capsys, "--episodes", "4", "--seed", seed, "--checkpoint-every", "0",
                      "--out", str(tmp_path / name))[0] == 0
    a, b, c = (_returns(tmp_path / n) for n in "abc")
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("extra", [[], ["--time-input", "slot"], ["--lr-decay-episodes", "10"]])
def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path: Path, capsys, extra: list[str]):
    from safetensors import safe_open

    full, part = tmp_path / "full", tmp_path / "part"
    assert _train(capsys, "--episodes", "12", "--checkpoint-every", "4", "--out", str(full), *extra)[0] == 0
    assert _train(capsys, "--episodes", "8", "--checkpoint-every", "4", "--out", str(part), *extra)[0] == 0
    with safe_open(str(part / "resume.safetensors"), framework="pt") as f:  # past the 100-step warm-up:
        assert int(f.get_tensor("counter.updates")) > 0  # the checkpoint holds trained networks
        assert any(k.startswith("adam.") for k in f.keys())  # and Adam's moments
        assert set(f.get_tensor("buffer.slot").unique().tolist()) == set(range(20))  # each transition's slot
    code, res = _train(capsys, "--resume", str(part), "--episodes", "12")
    assert code == 0 and res["episodes"] == 12
    assert sorted(p.name for p in part.glob("run*.mcap")) == ["run.1.mcap", "run.mcap"]
    log = open_log(part)
    assert [e["episode"] for e in log.episodes()] == list(range(12))
    # the replay buffer, networks, optimiser and RNG states are all restored: bit-identical
    assert np.array_equal(_returns(full), _returns(part))


def test_the_step_size_schedule_changes_training_only_where_it_scales(tmp_path: Path, capsys):
    """An end ratio of 1 is constant step sizes, bit for bit; a decay to 0.1 trains differently once
    updates start (the smoke preset's 100-step warm-up fills episodes 0-4 of 20 slots)."""
    runs = {"none": [], "ratio1": ["--lr-decay-episodes", "4", "--lr-end-ratio", "1.0"],
            "decay": ["--lr-decay-episodes", "4", "--lr-end-ratio", "0.1"]}
    for name, extra in runs.items():
        assert _train(capsys, "--episodes", "8", "--checkpoint-every", "0", "--out", str(tmp_path / name),
                      *extra)[0] == 0
    none, ratio1, decay = (_returns(tmp_path / n) for n in runs)
    assert np.array_equal(none, ratio1)
    assert np.array_equal(none[:5], decay[:5])  # the warm-up: no update yet
    assert not np.array_equal(none[5:], decay[5:])


def test_resume_keeps_the_runs_record_mode_unless_record_is_given(tmp_path: Path, capsys):
    from mcap.reader import make_reader

    def segment(name: str) -> tuple[str, int]:
        """(the record mode in the segment's pfdrl.run config, its /pfdrl/step messages)."""
        with open(out / name, "rb") as f:
            reader = make_reader(f)
            meta = next(m for m in reader.iter_metadata() if m.name == "pfdrl.run")
            f.seek(0)
            steps = sum(1 for _ in make_reader(f).iter_messages(topics=["/pfdrl/step"]))
        return json.loads(meta.metadata["config"])["train"]["record"], steps

    out = tmp_path / "run"
    assert _train(capsys, "--episodes", "2", "--record", "summary", "--out", str(out))[0] == 0
    assert _train(capsys, "--resume", str(out), "--episodes", "4")[0] == 0
    assert segment("run.mcap") == ("summary", 0)
    assert segment("run.1.mcap") == ("summary", 0)  # was "all": --record's default replaced the run's mode
    assert _train(capsys, "--resume", str(out), "--episodes", "6", "--record", "all")[0] == 0
    assert segment("run.2.mcap") == ("all", 2 * 20)  # 2 episodes of the smoke scenario's 20 slots
    assert _train(capsys, "--resume", str(out), "--episodes", "8")[0] == 0
    assert segment("run.3.mcap") == ("all", 2 * 20)  # the mode of the last segment, not of the first


def test_out_holding_a_run_is_refused_and_untouched(tmp_path: Path, capsys):
    out = tmp_path / "run"
    assert _train(capsys, "--episodes", "2", "--out", str(out))[0] == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    code = main([*FRESH, "--episodes", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "already holds a run" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    f = tmp_path / "file"
    f.write_text("x")
    assert main([*FRESH, "--episodes", "2", "--out", str(f)]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("args,needle", [
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--alpha", "1.5"], "--alpha must be in [0, 1]"),
    (["--lr-actor", "-1"], "--lr-actor must be > 0"),
    (["--hidden", "64,x"], "--hidden"),
    (["--algo", "dqn"], "'--algo': 'dqn' is not one of 'maddpg', 'f-maddpg'"),
    (["--preset", "fast"], "'--preset': 'fast' is not one of 'cpu', 'paper', 'paper-cadence', 'smoke'"),
    (["--record", "every:0"], "--record"),
    (["--device", "cuda"], "--device"),
    (["--episodes", "5", "--envs", "2"], "multiple of --envs"),
    (["--scenario", "nope"], "unknown scenario 'nope'"),
    (["--episodes", "x"], "--episodes"),
])
def test_bad_values_exit_2_with_one_line_and_create_nothing(tmp_path: Path, capsys, args, needle):
    out = tmp_path / "run"
    if args[:2] == ["--device", "cuda"]:
        import torch

        if torch.cuda.is_available():
            pytest.skip("a GPU is present")
    code = main([*SMOKE, *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not any(out.glob("run*.mcap"))


@pytest.mark.parametrize("device", ["cuda:x", "cudax", "cuda:-1", "cuda:01", "cuda:", "gpu"])
def test_a_device_torch_would_refuse_is_refused_first_with_one_line(tmp_path: Path, capsys, device: str):
    out = tmp_path / "run"
    code = main([*SMOKE, "--device", device, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and f"--device: '{device}' is not cpu or cuda[:K]" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_a_gpu_index_past_the_machines_gpus_is_refused_before_anything_is_written(
        tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a machine with two GPUs, as far as
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)  # the check can tell
    out = tmp_path / "run"
    for argv in ([*SMOKE, "--device", "cuda:2", "--out", str(out)],
                 ["compare", "--scenario", "smoke", "--preset", "smoke", "--device", "cuda:7", "--out", str(out)]):
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and "this machine has 2 CUDA GPU(s), cuda:0 to cuda:1" in err, err
        assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_divergence_stops_with_a_clear_message_and_keeps_the_checkpoint(tmp_path: Path, capsys, monkeypatch):
    from pfdrl_cli.learn import StackedMaddpg

    calls = {"n": 0}

    def check_finite(self):
        calls["n"] += 1
        return "critic.eval" if calls["n"] >= 3 else None

    monkeypatch.setattr(StackedMaddpg, "check_finite", check_finite)
    out = tmp_path / "run"
    code = main([*FRESH, "--episodes", "6", "--checkpoint-every", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "diverged at episode 2" in err and "critic.eval" in err and "ep2" in err
    log = open_log(out)
    assert log.checkpoint_names() == ["ep2"]
    assert [e["episode"] for e in log.episodes()] == [0, 1]


@pytest.mark.slow
def test_sigterm_finishes_the_episode_checkpoints_and_resumes(tmp_path: Path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "pfdrl_cli.cli", *FRESH, "--episodes", "400", "--checkpoint-every", "0",
           "--out", str(out), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)

    def episodes() -> int:
        from pfdrl_cli.errors import PfdrlError
        from pfdrl_cli.record import open_log

        try:
            return len(open_log(out).episodes())
        except PfdrlError:  # not created yet, or nothing readable in it yet
            return 0

    deadline = time.time() + 120  # an episode is logged (not a fixed sleep: the cores are shared)
    while episodes() < 1:
        assert proc.poll() is None, proc.stderr.read().decode()[-500:] if proc.stderr else ""
        assert time.time() < deadline, "no episode logged in 120 s"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr.decode()
    res = json.loads(stdout)
    assert res["status"] == "interrupted" and 0 < res["episodes"] < 400
    assert res["resume_command"] == f"pfdrl train --resume {out}"
    log = open_log(out)
    assert not log.truncated
    assert log.checkpoint_names() == [f"ep{res['episodes']}"]
    done = subprocess.run([sys.executable, "-m", "pfdrl_cli.cli", "train", "--resume", str(out),
                           "--episodes", str(res["episodes"] + 2), "--json"], capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    assert json.loads(done.stdout)["episodes"] == res["episodes"] + 2


def test_config_file_reproduces_a_run_exactly_and_flags_override(tmp_path: Path, capsys):
    from pfdrl_cli.config_file import read_config

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert _train(capsys, "--episodes", "4", "--seed", "7", "--alpha", "0.5", "--lr-critic", "0.002",
                  "--hidden", "32,32", "--checkpoint-every", "2", "--out", str(a))[0] == 0
    cfg = read_config(a / "config.toml")
    assert cfg["learner"]["alpha"] == 0.5 and cfg["learner"]["hidden"] == [32, 32]
    assert cfg["train"]["seed"] == 7 and cfg["scenario"]["num_users"] == 6
    assert main(["train", "--config", str(a / "config.toml"), "--out", str(b), "--json"]) == 0
    capsys.readouterr()
    la, lb = open_log(a), open_log(b)
    for ea, eb in zip(la.episodes(), lb.episodes(), strict=True):  # identical apart from wall-clock fields
        for key in ("episode", "env_seed", "return", "avg_rate_bps", "energy_j", "violations", "initial_user_xy"):
            assert np.array_equal(np.asarray(ea[key]), np.asarray(eb[key])), key
    np.testing.assert_array_equal([m["critic_loss"] for m in la.train_metrics()],
                                  [m["critic_loss"] for m in lb.train_metrics()])  # NaN (no update yet) == NaN
    for k in la.recorded_episodes():
        sa, sb = la.steps(k, raw=True), lb.steps(k, raw=True)
        assert all(np.array_equal(sa[f], sb[f]) for f in sa)
    ca, _ = la.load_checkpoint("ep4")
    cb, _ = lb.load_checkpoint("ep4")
    assert all(np.array_equal(ca[k], cb[k]) for k in ca)
    # a flag overrides the file
    assert main(["train", "--config", str(a / "config.toml"), "--alpha", "0.9", "--episodes", "2",
                 "--out", str(c), "--json"]) == 0
    capsys.readouterr()
    assert read_config(c / "config.toml")["learner"]["alpha"] == 0.9


@pytest.mark.parametrize("text,needle", [
    ("[learner]\nalpha = 2.0\n", "alpha must be in [0, 1]"),
    ("[learner]\nlr_actr = 0.1\n", "unknown learner option 'lr_actr'"),
    ("[train]\nepisodes = \"many\"\n", "key 'train.episodes' must be int"),
    ("[training]\n", "unknown table [training]"),
    ("[scenario]\nnum_users = -3\n", "key 'num_users' must be > 0"),
    ("[train\n", "TOML syntax error"),
])
def test_bad_config_files_give_one_line_naming_the_file(tmp_path: Path, capsys, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    assert main(["train", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(p) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("shield", "broken"), [("map", False), ("off", True)])
def test_shield_keeps_every_logged_slot_free_of_violations(tmp_path: Path, capsys, shield, broken):
    """With the default shield no training slot breaks 6b-6e (walls, obstacles, UAV pairs);
    without it the random warmup from the corners breaks them. The log holds executed actions."""
    out = tmp_path / shield
    code = main(["train", "--scenario", "paper-30", "--preset", "smoke", "--episodes", "2",
                 "--shield", shield, "--checkpoint-every", "0", "--out", str(out), "--json"])
    capsys.readouterr()
    assert code == 0
    log = open_log(out)
    violations = sum(int(np.sum(ep["violations"])) for ep in log.episodes())
    assert (violations > 0) is broken
    assert log.metadata["config"]["learner"]["shield"] == shield


def test_trained_shielded_policy_beats_random_and_matches_hover_without_violations(tmp_path: Path, capsys):
    """End to end through the CLI: train on smoke (120 episodes), then `evaluate --against`.
    The final checkpoint exists even with --checkpoint-every 0 (at the end only, as --help says)."""
    run = tmp_path / "run"
    assert main([*FRESH, "--episodes", "120", "--envs", "4", "--checkpoint-every", "0", "--record", "summary",
                 "--out", str(run), "--json"]) == 0
    capsys.readouterr()
    assert open_log(run).checkpoint_names() == ["ep120"]
    assert main(["evaluate", str(run), "--episodes", "16", "--against", "random,hover", "--out", str(tmp_path / "ev"),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["violations"] == 0.0
    assert res["mean_return"] > res["against"]["random"]["mean_return"] + 10.0
    assert res["mean_return"] > res["against"]["hover"]["mean_return"] - 0.5  # smoke: 20 slots leave little to gain


def test_buffer_holds_the_actor_action_and_the_log_the_shielded_one(tmp_path: Path, capsys):
    # The critic is queried at pi(o) (eqs 9 and 11), so it is trained on the actor's action; the
    # shield is part of the environment and the log records what was executed.
    from safetensors.numpy import load_file

    out = tmp_path / "run"
    assert _train(capsys, "--episodes", "2", "--checkpoint-every", "0", "--out", str(out))[0] == 0
    buf = load_file(str(out / "resume.safetensors"))["buffer.action"][0]  # [C, N, 2], ring order
    log = open_log(out)
    logged = np.concatenate([log.steps(k, raw=True)["action"] for k in range(2)])
    assert buf.shape == logged.shape
    assert np.all(np.linalg.norm(logged, axis=-1) <= 1 + 1e-6)  # the shield's output is in the unit disc
    assert np.any(np.linalg.norm(buf, axis=-1) > 1.01)  # the actor's (uniform warm-up) actions are not
    same = np.all(buf == logged, axis=-1)
    assert 0.3 < same.mean() < 1.0  # equal wherever the shield let the action through


def _batch_spec(dirs: list[Path], seeds: tuple[int, ...], episodes: int, resume: bool = False, **learner: object):
    from pfdrl_cli.learn import LearnerConfig
    from pfdrl_cli.sim import load_scenario
    from pfdrl_cli.training import TrainSpec

    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    cfg = LearnerConfig.from_preset("smoke", **{"algo": "pf-maddpg", **learner})
    return TrainSpec(scenario=load_scenario("smoke"), learner=cfg,
                     episodes=episodes, seeds=seeds, run_dirs=tuple(dirs), record="summary", checkpoint_every=0,
                     preset="smoke", resume=resume)


def test_a_batch_resumes_as_one_learner_exactly_and_refuses_runs_stopped_apart(tmp_path: Path):
    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.training import train

    ref, part = [tmp_path / "ref" / s for s in "ab"], [tmp_path / "part" / s for s in "ab"]
    list(train(_batch_spec(ref, (0, 1), 12)))
    list(train(_batch_spec(part, (0, 1), 8)))  # 160 slots: past the 100-step warm-up, updates ran
    list(train(_batch_spec(part, (0, 1), 12, resume=True)))
    for a, b in zip(part, ref, strict=True):
        assert np.array_equal(_returns(a), _returns(b)) and len(_returns(a)) == 12
    assert not np.array_equal(_returns(ref[0]), _returns(ref[1]))  # two runs, not one twice
    apart = [tmp_path / "apart" / s for s in "ab"]
    list(train(_batch_spec(apart[:1], (0,), 2)))
    list(train(_batch_spec(apart[1:], (1,), 3)))
    with pytest.raises(UsageError, match="not checkpointed together"):
        list(train(_batch_spec(apart, (0, 1), 6, resume=True)))


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_damaged_resume_file_is_refused_with_one_line_and_nothing_is_written(tmp_path: Path, damage: str):
    # `_resume` reads the files tensor by tensor (safe_open); a cut or foreign file must still be a
    # one-line DataError naming it, before any run's log, summary or resume file is touched.
    from pfdrl_cli.errors import DataError
    from pfdrl_cli.training import train

    dirs = [tmp_path / s for s in "ab"]
    list(train(_batch_spec(dirs, (0, 1), 2)))
    bad = dirs[1] / "resume.safetensors"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"\x80\x04not a safetensors file" * 10)
    before = {p: p.read_bytes() for d in dirs for p in sorted(d.iterdir())}
    with pytest.raises(DataError, match="not a valid safetensors resume file") as e:
        list(train(_batch_spec(dirs, (0, 1), 4, resume=True)))
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
    assert {p: p.read_bytes() for d in dirs for p in sorted(d.iterdir())} == before


def test_a_busy_run_is_refused_before_any_resume_file_is_read_and_the_locks_taken_are_released(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # Run b of a 2-run batch is held by another trainer. The refusal must come from the lock, before
    # `_resume` reads run a's file (seconds and buffers' worth of memory at full size, for a file
    # its owner may be replacing), and run a's lock, taken first, must be free again afterwards.
    from pfdrl_cli import training
    from pfdrl_cli.errors import UsageError

    dirs = [tmp_path / s for s in "ab"]
    list(training.train(_batch_spec(dirs, (0, 1), 2)))
    before = {p: p.read_bytes() for d in dirs for p in sorted(d.iterdir())}

    def read_too_early(*args: object) -> None:
        raise AssertionError("a resume file was read, or a learner built, before every run's lock was taken")

    monkeypatch.setattr(training, "_resume", read_too_early)
    monkeypatch.setattr("pfdrl_cli.learn.StackedMaddpg", read_too_early)  # nor its buffers allocated
    with training.RunLock(dirs[1]):
        with pytest.raises(UsageError, match="another pfdrl process is training into it") as e:
            list(training.train(_batch_spec(dirs, (0, 1), 4, resume=True)))
        assert str(dirs[1]) in str(e.value)
        with training.RunLock(dirs[0]):  # released by the refusal, not held until the process ends
            pass
    assert {p: p.read_bytes() for d in dirs for p in sorted(d.iterdir())} == before


@pytest.mark.parametrize(("horizon", "discount"), [(0, 0.0), (5, 0.0), (0, 0.99)])
def test_hover_shaping_adds_gamma_phi_next_minus_phi_to_the_stored_rewards_only(tmp_path: Path, capsys,
                                                                                 horizon: int, discount: float):
    """`--shaping hover` stores r + gamma Phi(s') - Phi(s) with Phi(s) = hover_reward(s) / (1 - g)
    (shaping_horizon 0) or hover_reward(s) (1 - g^H) / (1 - g) (H slots of hovering), g = gamma or
    the shaping_discount, Phi a function of the stored state alone (Ng et al. 1999); the TD
    discount stays gamma and the log keeps eq 7's reward."""
    from safetensors.numpy import load_file

    from pfdrl_cli.sim import load_scenario
    from pfdrl_cli.sim import physics as ph

    sc, gamma = load_scenario("smoke"), 0.9
    g = discount or gamma
    scale = 1.0 / (1.0 - g) if horizon == 0 else sum(g**i for i in range(horizon))
    runs = {}
    for shaping in ("none", "hover"):  # 4 episodes = 80 slots < the 100-step warm-up: no update, same actions
        d = tmp_path / shaping
        code, _ = _train(capsys, "--episodes", "4", "--shaping", shaping, "--gamma", str(gamma), "--out", str(d),
                         "--record", "all", *(["--shaping-horizon", str(horizon)] if shaping == "hover" else []),
                         *(["--shaping-discount", str(discount)] if shaping == "hover" and discount else []))
        assert code == 0
        runs[shaping] = load_file(str(d / "resume.safetensors"))
    a, b = runs["none"], runs["hover"]
    for k in ("buffer.state", "buffer.next_state", "buffer.action"):
        assert np.array_equal(a[k], b[k])
    assert a["buffer.reward"].shape == (1, 80, sc.num_uavs)

    def phi(state: np.ndarray) -> np.ndarray:  # [T, S] normalised -> [T, N]
        xy = (state.astype(np.float64) + 1.0) * (sc.area_m / 2.0)
        N = sc.num_uavs
        return ph.hover_reward(xy[:, : 2 * N].reshape(-1, N, 2), xy[:, 2 * N :].reshape(-1, sc.num_users, 2),
                               sc) * scale

    s, s_next = a["buffer.state"][0], a["buffer.next_state"][0]
    expect = a["buffer.reward"][0] + gamma * phi(s_next) - phi(s)
    np.testing.assert_allclose(b["buffer.reward"][0], expect, rtol=0, atol=2e-4)
    assert np.abs(b["buffer.reward"] - a["buffer.reward"]).max() > 1e-2  # the shaping is not ~0 here
    assert np.array_equal(_returns(tmp_path / "none"), _returns(tmp_path / "hover"))  # the log: eq 7


def test_shaping_horizon_allows_gamma_1_and_a_forever_potential_does_not():
    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.learn.config import LearnerConfig

    assert LearnerConfig(gamma=1.0, shaping_horizon=20).shaping_scale() == 20.0
    assert LearnerConfig(gamma=0.95).shaping_scale() == pytest.approx(20.0)
    assert LearnerConfig(gamma=0.5, shaping_horizon=3).shaping_scale() == pytest.approx(1.75)
    with pytest.raises(UsageError, match="gamma"):
        LearnerConfig(gamma=1.0)
    with pytest.raises(UsageError, match="shaping_horizon"):
        LearnerConfig(shaping_horizon=-1)
    with pytest.raises(UsageError, match="shaping_horizon .* with shaping none"):
        LearnerConfig(shaping="none", shaping_horizon=20)


def test_shaping_discount_sizes_the_potential_apart_from_the_td_discount():
    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.learn.config import LearnerConfig

    assert LearnerConfig(gamma=0.95, shaping_discount=0.99).shaping_scale() == pytest.approx(100.0)
    assert LearnerConfig(gamma=0.95, shaping_discount=0.9, shaping_horizon=2).shaping_scale() == pytest.approx(1.9)
    assert LearnerConfig(gamma=1.0, shaping_discount=0.5).shaping_scale() == pytest.approx(2.0)  # a finite potential
    for bad in (-0.1, 1.0):
        with pytest.raises(UsageError, match="shaping_discount"):
            LearnerConfig(shaping_discount=bad)
    with pytest.raises(UsageError, match="shaping_discount .* with shaping none"):
        LearnerConfig(shaping="none", shaping_discount=0.99)


def test_resume_refuses_a_learner_configured_unlike_the_one_that_trained_the_run(tmp_path: Path):
    """A compare re-run builds its config from today's defaults: a run started under others must
    not go on as a different learner on the same weights."""
    import json as _json

    import torch
    from safetensors.torch import load_file, save_file

    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.training import train

    d = [tmp_path / "a"]
    list(train(_batch_spec(d, (0,), 2, shaping="none", obs_encoding="raw")))
    with pytest.raises(UsageError, match="shaping 'none' there, 'hover' here"):
        list(train(_batch_spec(d, (0,), 4, resume=True)))
    list(train(_batch_spec(d, (0,), 4, resume=True, shaping="none", obs_encoding="raw")))  # the same: resumes
    # an ego run from before the own-first critic action (its config has no shaping field)
    e = [tmp_path / "e"]
    list(train(_batch_spec(e, (0,), 2)))
    sd = load_file(str(e[0] / "resume.safetensors"))
    meta = _json.loads(bytes(sd["meta.config"].numpy().tobytes()).decode())
    del meta["config"]["shaping"]
    sd["meta.config"] = torch.frombuffer(bytearray(_json.dumps(meta).encode()), dtype=torch.uint8).clone()
    save_file(sd, str(e[0] / "resume.safetensors"), metadata={"episodes_done": "2", "env_steps": "40",
                                                              "checkpoint": "ep2", "episodes_spawned": "2",
                                                              "noise_rng": _rng_state_json()})
    with pytest.raises(UsageError, match="before its critics' joint action became own-first"):
        list(train(_batch_spec(e, (0,), 4, resume=True, shaping="none")))


def test_resume_ignores_options_only_other_algorithms_read(tmp_path: Path):
    """target_mix is PF-MADDPG's: a maddpg run stored with the other value resumes; a pf-maddpg one does not."""
    from pfdrl_cli.errors import UsageError
    from pfdrl_cli.training import train

    for algo, resumes in (("maddpg", True), ("pf-maddpg", False)):
        d = [tmp_path / algo]
        list(train(_batch_spec(d, (0,), 2, algo=algo, target_mix="aggregation")))
        again = _batch_spec(d, (0,), 4, resume=True, algo=algo)
        if resumes:
            assert [ev.status for ev in train(again) if hasattr(ev, "status")] == ["finished"]
        else:
            with pytest.raises(UsageError, match="target_mix 'aggregation' there, 'every-update' here"):
                list(train(again))


def _rng_state_json() -> str:
    import json as _json

    return _json.dumps(np.random.default_rng(0).bit_generator.state)
