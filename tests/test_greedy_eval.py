"""Greedy evaluation during training (`train --eval-every`): what it logs, that `evaluate` reproduces
it, and that it leaves training exactly as it would be without it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pfdrl_cli.cli import main
from pfdrl_cli.learn.config import LearnerConfig
from pfdrl_cli.record import open_log
from pfdrl_cli.record import schema as S
from pfdrl_cli.rollout import EVAL_SEED, episode_seeds
from pfdrl_cli.sim import load_scenario
from pfdrl_cli.training import DoneEvent, TrainSpec, default_eval_every, train

SC = load_scenario("smoke")
CFG = LearnerConfig.from_preset("smoke")


def _spec(dirs: list[Path], seeds: list[int], *, episodes: int = 8, eval_every: int | None = 3, worlds: int = 3,
          resume: bool = False, checkpoint_every: int = 4, record: str = "all",
          learner: LearnerConfig = CFG) -> TrainSpec:
    return TrainSpec(scenario=SC, learner=learner, episodes=episodes, seeds=tuple(seeds), run_dirs=tuple(dirs),
                     checkpoint_every=checkpoint_every, eval_every=eval_every, eval_worlds=worlds, resume=resume,
                     record=record)


def _run(spec: TrainSpec, stop_after_batches: int | None = None) -> str:
    for d in spec.run_dirs:
        d.mkdir(parents=True, exist_ok=True)
    polls = {"n": 0}

    def should_stop() -> bool:
        polls["n"] += 1
        return stop_after_batches is not None and polls["n"] > stop_after_batches

    status = "finished"
    for ev in train(spec, should_stop):
        if isinstance(ev, DoneEvent):
            status = ev.status
    return status


def _content(run_dir: Path) -> dict:
    """What a log holds, without wall-clock fields and without where a resume split it."""
    log = open_log(run_dir)
    def strip(e: dict) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in e.items() if k != "wall_s"}
    steps = {k: {f: v.tolist() for f, v in log.steps(k, raw=True).items()}
             for k in log.recorded_episodes() + log.recorded_evaluations()}
    return {"episodes": [strip(e) for e in log.episodes()], "evaluations": [strip(e) for e in log.evaluations()],
            "train": json.dumps(log.train_metrics()), "steps": steps,  # as text: NaN losses compare equal
            "checkpoints": {n: {k: v.tolist() for k, v in log.load_checkpoint(n)[0].items()}
                            for n in log.checkpoint_names()}}


def _resume_tensors(run_dir: Path) -> tuple[dict, dict]:
    from safetensors import safe_open

    with safe_open(str(run_dir / "resume.safetensors"), framework="np") as f:
        meta = {k: v for k, v in f.metadata().items() if k != "checksum"}
        return {k: f.get_tensor(k) for k in f.keys()}, meta


def test_the_default_period_gives_about_twenty_evaluations_and_short_runs_some():
    assert default_eval_every(300) == 15 and 300 // 15 == 20
    assert default_eval_every(100) == 5 and default_eval_every(1000) == 50
    assert default_eval_every(40) == 5  # 8 evaluations
    assert default_eval_every(4) == 5  # the end only
    assert default_eval_every(300, num_envs=4) == 16  # evaluations fall between batches of 4
    assert default_eval_every(301) == 16


def test_evaluation_leaves_training_exactly_as_without_it(tmp_path: Path):
    on, off = tmp_path / "on", tmp_path / "off"
    _run(_spec([on], [5], eval_every=3))
    _run(_spec([off], [5], eval_every=0))
    a, b = _content(on), _content(off)
    assert a["episodes"] == b["episodes"] and a["train"] == b["train"]  # returns, seeds, slots, metrics
    assert {k: v for k, v in a["steps"].items() if not S.is_training_eval(k)} == b["steps"]
    assert b["evaluations"] == [] and len(a["evaluations"]) == 4 * 3  # before training, after 3, 6 and 8 (the end)
    ta, ma = _resume_tensors(on)
    tb, mb = _resume_tensors(off)
    # noise generator state, episodes spawned, env steps; progress.csv has the 4 evaluations' rows too
    assert {**ma, "progress_rows": str(int(ma["progress_rows"]) - 4)} == mb
    assert ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta)  # learner and replay buffer
    # the evaluation points that are not checkpoints carry the actors only; the others are full checkpoints
    log = open_log(on)
    assert log.checkpoint_names() == ["ep0", "ep3", "ep4", "ep6", "ep8"]
    actors, meta = log.load_checkpoint("ep3")
    assert meta["contents"] == "actors" and all(k.startswith(("actor.eval.", "meta.")) for k in actors)
    assert any(k.startswith("critic.") for k in log.load_checkpoint("ep4")[0])


@pytest.mark.parametrize("time_input", ["none", "slot"])
def test_an_evaluation_is_what_evaluate_gives_for_its_checkpoint(tmp_path: Path, capsys, time_input: str):
    run = tmp_path / "run"  # slot: the actors read t, which evaluate's rollout gives them as training's did
    _run(_spec([run], [2], eval_every=3, worlds=3, learner=LearnerConfig.from_preset("smoke", time_input=time_input)))
    log = open_log(run)
    evs = log.evaluations()
    assert [(e["trained_episodes"], e["world"]) for e in evs] == [(k, w) for k in (0, 3, 6, 8) for w in range(3)]
    assert all(e["phase"] == "eval" and e["episode"] == S.eval_episode_number(e["trained_episodes"], e["world"])
               for e in evs)
    assert [e["env_seed"] for e in evs[:3]] == episode_seeds(EVAL_SEED, 0, 3).tolist()  # the standard worlds
    assert len({tuple(e["return"]) for e in evs}) > 3  # the actors change between the evaluations
    for K in (0, 3, 6, 8):  # ep0, ep3 and ep6 hold the actors only, ep8 is the final full checkpoint
        out = tmp_path / f"eval{K}"
        # the defaults: the run's --eval-worlds (3) of the standard worlds, seed 1000000
        assert main(["evaluate", str(run), "--checkpoint", f"ep{K}", "--out", str(out), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["seed"] == EVAL_SEED and res["episodes"] == 3
        detail = json.loads((out / "summary.json").read_text())["episodes_detail"]
        logged = [e for e in evs if e["trained_episodes"] == K]
        assert [d["return"] for d in detail] == [e["return"] for e in logged]  # exact, per UAV and world
        assert [d["env_seed"] for d in detail] == [e["env_seed"] for e in logged]


def test_a_baseline_plays_the_same_worlds_by_default(tmp_path: Path, capsys):
    run = tmp_path / "run"
    _run(_spec([run], [0], episodes=3, eval_every=3, worlds=16))
    assert main(["evaluate", "--policy", "nearest", "--scenario", "smoke", "--out", str(tmp_path / "n"),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    detail = json.loads((tmp_path / "n" / "summary.json").read_text())["episodes_detail"]
    assert res["seed"] == EVAL_SEED and len(detail) == 16
    assert [d["env_seed"] for d in detail] == [e["env_seed"] for e in open_log(run).evaluations()][:16]
    # --seed still picks other worlds
    assert main(["evaluate", "--policy", "nearest", "--scenario", "smoke", "--episodes", "2", "--seed", "7",
                 "--out", str(tmp_path / "s7"), "--json"]) == 0
    capsys.readouterr()
    other = json.loads((tmp_path / "s7" / "summary.json").read_text())["episodes_detail"]
    assert [d["env_seed"] for d in other] == episode_seeds(7, 0, 2).tolist()


def test_resume_with_evaluation_gives_the_uninterrupted_log(tmp_path: Path):
    full, part = tmp_path / "full", tmp_path / "part"
    _run(_spec([full], [1], episodes=10, eval_every=2, checkpoint_every=4))
    # stopped after 5 batches: checkpoint ep5 (resume file), evaluations at 2 and 4 already logged
    assert _run(_spec([part], [1], episodes=10, eval_every=2, checkpoint_every=4), stop_after_batches=5) \
        == "interrupted"
    assert [e["trained_episodes"] for e in open_log(part).evaluations()][-1] == 4
    assert _run(_spec([part], [1], episodes=10, eval_every=2, checkpoint_every=4, resume=True)) == "finished"
    assert len(open_log(part).segments) == 2
    a, b = _content(full), _content(part)
    assert a["episodes"] == b["episodes"] and a["evaluations"] == b["evaluations"] and a["steps"] == b["steps"]
    assert a["train"] == b["train"]
    assert {k: v for k, v in b["checkpoints"].items() if k != "ep5"} == a["checkpoints"]  # ep5: the stop's own


def test_a_crash_past_the_last_checkpoint_resumes_to_the_uninterrupted_log(tmp_path: Path):
    full, part = tmp_path / "full", tmp_path / "part"
    _run(_spec([full], [1], episodes=8, eval_every=2, checkpoint_every=4))
    polls = {"n": 0}

    def crash() -> bool:  # a failure after 7 batches: the log holds the evaluation after 6, the resume file ep4
        polls["n"] += 1
        if polls["n"] > 7:
            raise RuntimeError("crash")
        return False

    part.mkdir()
    with pytest.raises(RuntimeError):
        for _ in train(_spec([part], [1], episodes=8, eval_every=2, checkpoint_every=4), crash):
            pass
    assert {e["trained_episodes"] for e in open_log(part).evaluations()} == {0, 2, 4, 6}
    assert _run(_spec([part], [1], episodes=8, eval_every=2, checkpoint_every=4, resume=True)) == "finished"
    assert _content(full) == _content(part)  # the evaluation after 6 re-run identically, its copy replaced


def test_batched_runs_each_get_their_own_curve(tmp_path: Path):
    _run(_spec([tmp_path / "b0", tmp_path / "b1"], [3, 4], episodes=6, eval_every=3, worlds=2))
    _run(_spec([tmp_path / "a0"], [3], episodes=6, eval_every=3, worlds=2))
    _run(_spec([tmp_path / "a1"], [4], episodes=6, eval_every=3, worlds=2))
    for batched, alone in (("b0", "a0"), ("b1", "a1")):
        assert _content(tmp_path / batched)["evaluations"] == _content(tmp_path / alone)["evaluations"]
    assert _content(tmp_path / "b0")["evaluations"] != _content(tmp_path / "b1")["evaluations"]


def test_evaluations_log_their_slots_by_world_at_one_instant_and_without_a_scene(tmp_path: Path):
    run = tmp_path / "run"
    spec = _spec([run], [0], episodes=4, eval_every=2, worlds=3, record="every:2", checkpoint_every=0)
    _run(TrainSpec(**{**spec.__dict__, "foxglove": True}))
    log = open_log(run)
    # every:2 records worlds 0 and 2 of each evaluation, as `evaluate --record every:2` records episodes 0 and 2
    assert log.recorded_evaluations() == [S.eval_episode_number(k, w) for k in (0, 2, 4) for w in (0, 2)]
    assert log.topic_counts[S.SCENE_TOPIC] == 2 * SC.episode_slots  # training episodes 0 and 2 only
    from mcap.reader import make_reader

    slot_ns = int(SC.slot_s * 1e9)
    with open(run / "run.mcap", "rb") as f:
        times = {}
        for _, _ch, msg in make_reader(f).iter_messages(topics=[S.STEP_TOPIC]):
            times.setdefault(msg.log_time, 0)
            times[msg.log_time] += 1
    origin = log.log_time_origin_ns
    # an evaluation after K episodes sits at the start of episode K: all its slots at that instant
    for K in (0, 2, 4):
        assert times[origin + K * SC.episode_slots * slot_ns] == 2 * SC.episode_slots + (K < 4)
    from pfdrl_cli.record.verify import verify_log

    report = verify_log(log)
    assert report["ok"] and report["verified"] == 2 + 6  # training episodes 0, 2 and the six evaluations


def test_load_run_and_results_carry_the_greedy_curve(tmp_path: Path):
    from pfdrl_cli.analysis import load_run
    from pfdrl_cli.analysis.api import eval_arrays
    from pfdrl_cli.analysis.grid import Cell, read_results, write_results

    run = tmp_path / "run"
    _run(_spec([run], [0], episodes=6, eval_every=3, worlds=2))
    r = load_run(run)
    evs = open_log(run).evaluations()
    assert r.eval_episode.tolist() == [0, 3, 6] and r.eval_return.shape == (3, 2, SC.num_uavs)
    assert r.eval_return[2, 0].tolist() == evs[4]["return"]
    assert r.eval_curve.tolist() == [np.mean([e["return"] for e in evs[2 * p:2 * p + 2]]) for p in range(3)]
    assert len(r.episodes) == 6  # the training curve stays the training episodes
    cell = Cell("smoke", "smoke", None, None, "pf-maddpg", None, 0, 6, "smoke")
    res = read_results(write_results(run, cell, open_log(run).episodes(), 1.0, {}, evaluations=evs))
    assert res.eval_episode.tolist() == [0, 3, 6]
    np.testing.assert_allclose(res.eval_return, r.eval_return, rtol=0, atol=5e-7)  # 6 decimals
    # a point missing one of its worlds (a log cut inside it) is left out
    part = [{"trained_episodes": 3, "world": 0, "return": [1.0, 2.0]}, {"trained_episodes": 3, "world": 1,
            "return": [3.0, 4.0]}, {"trained_episodes": 6, "world": 0, "return": [5.0, 6.0]}]
    ep, ret = eval_arrays(part, 2)
    assert ep.tolist() == [3] and ret.tolist() == [[[1.0, 2.0], [3.0, 4.0]]]


def test_export_has_the_evaluations_with_their_point_and_world(tmp_path: Path, capsys):
    run = tmp_path / "run"
    _run(_spec([run], [0], episodes=3, eval_every=3, worlds=2))
    assert main(["export", str(run), "--out", str(tmp_path / "x")]) == 0
    rows = (tmp_path / "x" / "evaluations.csv").read_text().splitlines()
    assert rows[0].startswith("episode,uav,trained_episodes,world,return")
    assert len(rows) == 1 + 2 * 2 * SC.num_uavs  # before training and after 3, two worlds each
    assert rows[1].split(",")[:4] == [str(S.eval_episode_number(0, 0)), "0", "0", "0"]
    assert rows[-1].split(",")[:4] == [str(S.eval_episode_number(3, 1)), str(SC.num_uavs - 1), "3", "1"]
    slots = (tmp_path / "x" / "slots.csv").read_text().splitlines()
    assert sum(r.startswith(str(S.eval_episode_number(3, 1)) + ",") for r in slots) == SC.episode_slots * SC.num_uavs


@pytest.mark.parametrize("args, message", [
    (["--episodes", "4", "--envs", "2", "--eval-every", "3"], "--eval-every (3) must be a multiple of --envs (2)"),
    (["--episodes", "4", "--eval-worlds", "0"], "--eval-worlds must be in [1, 1000]"),
    (["--episodes", "4", "--eval-every", "-1"], "--eval-every must be in"),
])
def test_bad_evaluation_options_are_one_line(tmp_path: Path, capsys, args, message):
    code = main(["train", "--scenario", "smoke", "--preset", "smoke", *args, "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_the_run_keeps_its_evaluation_options_in_config_and_on_resume(tmp_path: Path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "2", "--eval-every", "2",
                 "--eval-worlds", "2", "--out", str(run), "--json"]) == 0
    capsys.readouterr()
    assert "eval_every = 2\neval_worlds = 2" in (run / "config.toml").read_text()
    assert main(["train", "--resume", str(run), "--episodes", "4", "--eval-every", "1"]) == 2
    assert "--resume continues a run with its own --eval-every" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--episodes", "4", "--json"]) == 0
    capsys.readouterr()
    assert sorted({(e["trained_episodes"], e["world"]) for e in open_log(run).evaluations()}) == \
        [(k, w) for k in (0, 2, 4) for w in range(2)]


def test_a_default_eval_every_is_derived_again_from_the_configs_episodes_and_envs(tmp_path: Path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "5", "--out", str(a),
                 "--json"]) == 0  # the default --eval-every: 5
    capsys.readouterr()
    assert "eval_every =" not in (a / "config.toml").read_text()
    # with --envs 2 the default is 6 (a multiple of --envs), not the first run's 5, which it would refuse
    assert main(["train", "--config", str(a / "config.toml"), "--episodes", "6", "--envs", "2", "--out", str(b),
                 "--json"]) == 0
    capsys.readouterr()
    assert sorted({e["trained_episodes"] for e in open_log(b).evaluations()}) == [0, 6]
