"""`replay --verify`: an untouched log re-simulates bit for bit; an altered one names the slot."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pfdrl_cli.cli import main
from pfdrl_cli.record import RunWriter, open_log
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.verify import verify_episode, verify_log
from pfdrl_cli.rollout import run_policy_episodes
from pfdrl_cli.sim import POLICIES, load_scenario

SC = load_scenario("smoke")


def _log(path: Path, policy: str = "random", episodes: int = 3, record: str = "all") -> Path:
    rng = np.random.default_rng(1)
    with RunWriter(path, scenario=SC, algo=policy, seed=11, config={}, command="pytest", record=record) as w:
        for _ in run_policy_episodes(
            SC, lambda o, t: POLICIES[policy](o, SC, rng), episodes=episodes, num_envs=2, seed=11, writer=w
        ):
            pass
    return path


def rewrite(src: Path, dst: Path, edit: Callable[[str, bytes], bytes]) -> None:
    """Copy an MCAP file record by record, passing every message through `edit(topic, data)`."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start()
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schema_ids[rec.schema_id], rec.metadata
                )
                topics[rec.id] = rec.topic
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Message):
                w.add_message(
                    channel_ids[rec.channel_id],
                    rec.log_time,
                    edit(topics[rec.channel_id], rec.data),
                    rec.publish_time,
                    rec.sequence,
                )
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        w.finish()


def _alter_action(episode: int, slot: int, uav: int, delta: float) -> Callable[[str, bytes], bytes]:
    Step = S.message_classes()["Step"]

    def edit(topic: str, data: bytes) -> bytes:
        if topic != S.STEP_TOPIC:
            return data
        m = Step.FromString(data)
        if m.episode == episode and m.t == slot:
            m.action[2 * uav] = float(np.float32(m.action[2 * uav] - delta))
            return m.SerializeToString()
        return data

    return edit


def test_untouched_log_is_bit_identical(tmp_path):
    log = open_log(_log(tmp_path / "run.mcap"))
    report = verify_log(log)
    assert report["ok"] and report["verified"] == 3 and report["failed"] == 0
    assert all(r["ok"] and r["slots"] == SC.episode_slots for r in report["results"])


def test_altered_action_names_its_slot(tmp_path):
    src = _log(tmp_path / "run.mcap", policy="nearest")
    dst = tmp_path / "altered.mcap"
    rewrite(src, dst, lambda topic, data: data)
    assert verify_log(open_log(dst))["ok"]  # the copy itself is faithful
    rewrite(src, dst, _alter_action(episode=1, slot=7, uav=0, delta=0.5))
    log = open_log(dst)
    r = verify_episode(log, 1)
    assert not r["ok"] and r["slot"] == 7
    # the UAV flew somewhere else than the logged position says
    assert r["field"] == "uav_xy" and r["detail"]["index"][0] == 0
    assert verify_episode(log, 0)["ok"] and verify_episode(log, 2)["ok"]
    report = verify_log(log)
    assert not report["ok"] and report["failed"] == 1


def test_altered_reward_is_found(tmp_path):
    src = _log(tmp_path / "run.mcap", policy="hover")
    dst = tmp_path / "altered.mcap"
    Step = S.message_classes()["Step"]

    def edit(topic: str, data: bytes) -> bytes:
        m = Step.FromString(data) if topic == S.STEP_TOPIC else None
        if m is not None and m.episode == 2 and m.t == 13:
            m.reward[1] = np.nextafter(np.float32(m.reward[1]), np.float32(2))  # one ulp of float32
            return m.SerializeToString()
        return data

    rewrite(src, dst, edit)
    r = verify_episode(open_log(dst), 2)
    assert (r["ok"], r["slot"], r["field"], r["detail"]["index"]) == (False, 13, "reward", [1])


def test_summaries_carry_each_uavs_local_return_in_every_record_mode(tmp_path):
    """`local_return` [N] on /pfdrl/episode is eq 7 with the team mean dropped, summed over slots:
    equal (to float32 rounding) to the sum from the logged slots, its mean over UAVs the return's,
    the same with --record summary; verify re-simulates it and finds one altered bit."""
    from pfdrl_cli.analysis.grid import local_returns
    from pfdrl_cli.sim import physics as ph

    full, summary = (open_log(_log(tmp_path / f"{r}.mcap", episodes=4, record=r)) for r in ("all", "summary"))
    local = local_returns(full)
    assert local is not None and local.shape == (4, SC.num_uavs)
    np.testing.assert_array_equal(local_returns(summary), local)
    sc = dataclasses.replace(SC, reward_sharing="local")
    for i, ep in enumerate(full.episodes()):
        st = full.steps(ep["episode"])
        energy = st["energy_flight_j"].astype(np.float64) + st["energy_compute_j"]
        from_slots = ph.reward(st["rate_bps"].astype(np.float64), energy, st["violations"], sc).sum(axis=0)
        np.testing.assert_allclose(local[i], from_slots, rtol=0, atol=1e-4)
        assert np.mean(local[i]) == pytest.approx(np.mean(ep["return"]), rel=1e-12)
    assert np.ptp(local, axis=1).min() > 1e-3  # the UAVs earn different shares (random policy)
    assert verify_log(full)["ok"]
    dst = tmp_path / "altered.mcap"
    Episode = S.message_classes()["Episode"]

    def edit(topic: str, data: bytes) -> bytes:
        m = Episode.FromString(data) if topic == S.EPISODE_TOPIC else None
        if m is not None and m.episode == 1:
            m.local_return[-1] = float(np.nextafter(m.local_return[-1], np.inf))
            return m.SerializeToString()
        return data

    rewrite(tmp_path / "all.mcap", dst, edit)
    r = verify_episode(open_log(dst), 1)
    assert (r["ok"], r["slot"], r["field"]) == (False, None, "local_return")

    # episodes logged before the field (stripped here) take theirs from the slots, the others
    # from their summaries; without slots such an episode leaves the run without local returns
    def strip(episodes: set[int]) -> Callable[[str, bytes], bytes]:
        def edit(topic: str, data: bytes) -> bytes:
            m = Episode.FromString(data) if topic == S.EPISODE_TOPIC else None
            if m is not None and m.episode in episodes:
                m.ClearField("local_return")
                return m.SerializeToString()
            return data
        return edit

    rewrite(tmp_path / "all.mcap", dst, strip({0, 2}))
    mixed = open_log(dst)
    assert [bool(e["local_return"]) for e in mixed.episodes()] == [False, True, False, True]
    np.testing.assert_allclose(local_returns(mixed), local, rtol=0, atol=1e-4)
    assert verify_log(mixed)["ok"]
    rewrite(tmp_path / "summary.mcap", dst, strip({2}))
    assert local_returns(open_log(dst)) is None


def test_cli_verify(tmp_path, capsys):
    src = _log(tmp_path / "run.mcap", policy="nearest")
    assert main(["replay", str(src), "--verify", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["verified"] == 3
    assert main(["replay", str(src), "--verify"]) == 0
    assert "bit-identical" in capsys.readouterr().out
    dst = tmp_path / "altered.mcap"
    rewrite(src, dst, _alter_action(episode=2, slot=11, uav=1, delta=0.4))
    assert main(["replay", str(dst), "--verify", "--json"]) == 1
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    bad = [r for r in out["results"] if not r["ok"]]
    assert [(r["episode"], r["slot"]) for r in bad] == [(2, 11)]
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and "slot 11" in err[0] and "Traceback" not in cap.err
    assert main(["replay", str(dst), "--verify", "--episode", "0"]) == 0
    capsys.readouterr()
    assert main(["replay", str(dst), "--verify", "--episode", "2"]) == 1
    cap = capsys.readouterr()
    assert "differs at slot 11" in cap.out


def test_verify_summary_only_log_is_a_usage_error(tmp_path, capsys):
    src = _log(tmp_path / "run.mcap", record="summary")
    assert main(["replay", str(src), "--verify"]) == 2
    err = capsys.readouterr().err
    assert "no episode has recorded slots" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("record", ["every:2"])
def test_verify_every_k(tmp_path, record):
    log = open_log(_log(tmp_path / "run.mcap", episodes=5, record=record))
    report = verify_log(log)
    assert report["ok"] and [r["episode"] for r in report["results"]] == [0, 2, 4]


def test_a_log_recorded_on_another_cpu_still_reads_and_verifies_bit_for_bit(capsys):
    """tests/data/paper45-nearest-seed7-zen1.mcap is kept, not regenerated: `pfdrl evaluate --policy
    nearest --users 45 --episodes 1 --seed 7` with PFDRL_DETERMINISTIC_WALLCLOCK=1, recorded on
    2026-12-17 (9c115f4) on an AMD EPYC (Zen 1, AVX2: numpy's X86_V3 paths) with numpy 2.4.6. It must read
    and re-simulate bit for bit with today's code on any machine: a failure means that the
    simulator's numbers changed meaning since, or depend on the CPU (numpy's AVX-512 builds use
    other implementations of some transcendental functions), and either way shared logs stop
    verifying (docs/reliability.md, "Determinism")."""
    path = Path(__file__).parent / "data" / "paper45-nearest-seed7-zen1.mcap"
    log = open_log(path)
    assert not log.truncated and log.metadata["config"]["policy"] == "nearest"
    assert log.scenario.name == "paper-45" and log.scenario.num_users == 45
    assert main(["replay", str(path), "--verify", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["verified"] == 1 and out["results"][0]["slots"] == 200
    from pfdrl_cli.analysis import load_run

    # written before the summaries' local_return: the API says so with NaN, Fig. 3 uses the slots
    assert np.isnan(load_run(path).summaries["local_return"]).all()
    from pfdrl_cli.analysis.grid import local_returns

    assert local_returns(log) is not None
