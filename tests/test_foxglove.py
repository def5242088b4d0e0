"""/foxglove/scene with Foxglove's official protobuf schemas, and log times anchored to the wall clock."""

from __future__ import annotations

import json
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import orjson
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from pfdrl_cli.cli import main
from pfdrl_cli.record import RunWriter, open_log
from pfdrl_cli.record import foxglove as fox
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.verify import verify_log
from pfdrl_cli.rollout import run_policy_episodes
from pfdrl_cli.sim import POLICIES, load_scenario

SC = load_scenario("smoke")
DATA = Path(__file__).parent / "data"
# Written by pfdrl 0.1.0 (commit 0dd5fe3) with PFDRL_DETERMINISTIC_WALLCLOCK=1: `pfdrl evaluate --policy
# nearest --scenario smoke --episodes 1 --seed 3 --foxglove`; log format 1, /foxglove/scene as JSON.
JSON_SCENE_LOG = DATA / "smoke-nearest-seed3-foxglove-json.mcap"


def _nearest(obs: np.ndarray, t: int) -> np.ndarray:
    return POLICIES["nearest"](obs, SC, None)


def _write(path: Path, episodes: int = 2) -> Path:
    """`episodes` nearest-policy episodes of run seed 3, every slot recorded, with the scene."""
    with RunWriter(path, scenario=SC, algo="nearest", seed=3, config={}, command="pytest", foxglove=True) as w:
        list(run_policy_episodes(SC, _nearest, episodes=episodes, num_envs=episodes, seed=3, writer=w))
    return path


def _messages(path: Path, topic: str) -> list[tuple[object, object, object]]:
    with open(path, "rb") as f:
        return [(s, c, m) for s, c, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)]


def test_scene_channel_is_the_official_protobuf_scene_update(tmp_path, monkeypatch):
    monkeypatch.setenv("PFDRL_DETERMINISTIC_WALLCLOCK", "1")
    path = _write(tmp_path / "run.mcap")
    msgs = _messages(path, S.SCENE_TOPIC)
    assert len(msgs) == 2 * SC.episode_slots
    schema, channel, _ = msgs[0]
    assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
    assert schema.name == "foxglove.SceneUpdate"
    # the schema record is exactly Foxglove's published descriptors (foxglove-schemas-protobuf)
    assert schema.data == build_file_descriptor_set(SceneUpdate).SerializeToString()
    # the stock protobuf decoder builds the message from the file alone
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=[S.SCENE_TOPIC], log_time_order=False)]
    assert decoded[0].DESCRIPTOR.full_name == "foxglove.SceneUpdate"
    log = open_log(path)
    for m_raw, m in zip(msgs, decoded, strict=True):
        assert SceneUpdate.FromString(m_raw[2].data) == SceneUpdate.FromString(m.SerializeToString())
    # every slot's entity is the world of /pfdrl/step at the same slot
    for (_, _, raw), upd in zip(msgs[:SC.episode_slots], decoded, strict=False):
        (entity,) = upd.entities
        md = {kv.key: kv.value for kv in entity.metadata}
        k, t = int(md["episode"]), int(md["t"])
        st = log.steps(k)
        uav = [(c.pose.position.x, c.pose.position.y, c.pose.position.z) for c in entity.cubes]
        np.testing.assert_array_equal(np.array(uav)[:, :2], st["uav_xy"][t])
        assert all(z == SC.altitude_m for _, _, z in uav)
        users = np.array([(s.pose.position.x, s.pose.position.y) for s in entity.spheres])
        np.testing.assert_array_equal(users, st["user_xy"][t])
        grey = [s.color.r == fox.UNSERVED[0] and s.color.g == fox.UNSERVED[1] for s in entity.spheres]
        assert grey == (st["served"][t] < 0).tolist()
        assert [c.pose.position.x for c in entity.cylinders] == [ob[0] for ob in SC.obstacles]
        assert [x.text for x in entity.texts] == [f"uav_{n}" for n in range(SC.num_uavs)]
        links = [ln for ln in entity.lines if ln.type == ln.LINE_LIST]
        assert sum(len(ln.points) for ln in links) == 2 * int((st["served"][t] >= 0).sum())
        assert float(md["sim_time_s"]) == (k * SC.episode_slots + t) * SC.slot_s
        assert entity.timestamp.ToNanoseconds() == raw.log_time  # stamped like the message


def test_log_times_carry_real_dates_and_the_simulated_time(tmp_path, monkeypatch):
    monkeypatch.delenv("PFDRL_DETERMINISTIC_WALLCLOCK", raising=False)
    before = time.time_ns()
    path = _write(tmp_path / "run.mcap")
    log = open_log(path)
    origin = log.log_time_origin_ns
    assert origin % 1_000_000_000 == 0 and before - 1_000_000_000 < origin <= time.time_ns()
    assert log.metadata["log_format"] == "2"
    assert datetime.fromtimestamp(origin / 1e9, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ") == \
        log.metadata["created_utc"]
    T, slot_ns = SC.episode_slots, int(SC.slot_s * 1e9)
    Step = S.message_classes()["Step"]
    steps = _messages(path, S.STEP_TOPIC)
    assert len(steps) == 2 * T
    for _, _, m in steps:  # log_time - origin is the slot's simulated time, exactly
        s = Step.FromString(m.data)
        assert m.log_time - origin == (s.episode * T + s.t) * slot_ns
    assert [m.log_time - origin for _, _, m in _messages(path, S.EPISODE_TOPIC)] == [
        (k * T + T - 1) * slot_ns for k in range(2)
    ]
    scenes = _messages(path, S.SCENE_TOPIC)
    assert [m.log_time for _, _, m in scenes] == [m.log_time for _, _, m in steps]


def test_replay_verify_is_exact_whatever_the_wall_clock(tmp_path, monkeypatch):
    """Two runs at different wall-clock origins differ in log times only; both verify bit for bit."""
    monkeypatch.delenv("PFDRL_DETERMINISTIC_WALLCLOCK", raising=False)
    a = _write(tmp_path / "a.mcap")
    monkeypatch.setattr(time, "time_ns", lambda: 1_900_000_000 * 10**9 + 123)  # 2030-03-17
    b = _write(tmp_path / "b.mcap")
    la, lb = open_log(a), open_log(b)
    assert lb.log_time_origin_ns == 1_900_000_000 * 10**9 != la.log_time_origin_ns
    assert [m.data for _, _, m in _messages(a, S.STEP_TOPIC)] == [m.data for _, _, m in _messages(b, S.STEP_TOPIC)]
    for log in (la, lb):
        report = verify_log(log)
        assert report["ok"] and report["verified"] == 2


def test_a_resumed_segment_keeps_the_run_origin(tmp_path, monkeypatch):
    monkeypatch.delenv("PFDRL_DETERMINISTIC_WALLCLOCK", raising=False)
    monkeypatch.setattr(time, "time_ns", lambda: 1_800_000_000 * 10**9 + 5)
    _write(tmp_path / "run.mcap")
    monkeypatch.setattr(time, "time_ns", lambda: 1_800_000_777 * 10**9)  # resumed 13 minutes later
    with RunWriter(tmp_path, scenario=SC, algo="nearest", seed=3, config={}, command="resume", foxglove=True) as w:
        assert w.path.name == "run.1.mcap"
    log = open_log(tmp_path)
    assert [m["log_time_origin_ns"] for m in log.segment_metadata] == [1_800_000_000 * 10**9] * 2


def test_a_segment_after_a_format_1_segment_counts_from_zero_like_it(tmp_path, monkeypatch):
    monkeypatch.delenv("PFDRL_DETERMINISTIC_WALLCLOCK", raising=False)
    shutil.copy(JSON_SCENE_LOG, tmp_path / "run.mcap")
    with RunWriter(tmp_path, scenario=SC, algo="nearest", seed=3, config={}, command="resume") as w:
        assert w.slot_log_time(1, 0) == SC.episode_slots * int(SC.slot_s * 1e9)
    assert open_log(tmp_path / "run.1.mcap").log_time_origin_ns == 0


def test_a_json_scene_log_written_by_pfdrl_0_1_still_reads_and_verifies(capsys):
    log = open_log(JSON_SCENE_LOG)
    assert not log.truncated and log.metadata["log_format"] == "1" and log.log_time_origin_ns == 0
    assert log.topic_counts[S.SCENE_TOPIC] == SC.episode_slots
    (_, channel, _), *_ = _messages(JSON_SCENE_LOG, S.SCENE_TOPIC)
    assert channel.message_encoding == "json"
    assert main(["replay", str(JSON_SCENE_LOG), "--verify", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["verified"] == 1
    assert main(["info", str(JSON_SCENE_LOG), "--json"]) == 0


def test_the_protobuf_scene_shows_the_json_scene_s_world_in_fewer_bytes(tmp_path, monkeypatch):
    """The same episode recorded by pfdrl 0.1 (JSON scene) and now (protobuf): same UAVs, users and
    colours slot by slot; the protobuf messages take under two thirds of the JSON ones' bytes."""
    monkeypatch.setenv("PFDRL_DETERMINISTIC_WALLCLOCK", "1")
    path = _write(tmp_path / "run.mcap", episodes=1)
    old = [orjson.loads(m.data) for _, _, m in _messages(JSON_SCENE_LOG, S.SCENE_TOPIC)]
    new_raw = [m.data for _, _, m in _messages(path, S.SCENE_TOPIC)]
    assert len(old) == len(new_raw) == SC.episode_slots
    for o, n in zip(old, new_raw, strict=True):
        (oe,), (ne,) = o["entities"], SceneUpdate.FromString(n).entities
        xyz = lambda p: (p["x"], p["y"], p["z"])  # noqa: E731
        assert [xyz(c["pose"]["position"]) for c in oe["cubes"]] == [
            (c.pose.position.x, c.pose.position.y, c.pose.position.z) for c in ne.cubes]
        assert [xyz(s["pose"]["position"])[:2] for s in oe["spheres"]] == [
            (s.pose.position.x, s.pose.position.y) for s in ne.spheres]
        assert [tuple(s["color"].values()) for s in oe["spheres"]] == [
            (s.color.r, s.color.g, s.color.b, s.color.a) for s in ne.spheres]  # doubles in both
    old_bytes = sum(len(m.data) for _, _, m in _messages(JSON_SCENE_LOG, S.SCENE_TOPIC))
    assert sum(map(len, new_raw)) < 2 / 3 * old_bytes
