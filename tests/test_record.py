"""The log contract (docs/log-format.md): writer -> reader round trip, crash safety, trust model."""

from __future__ import annotations

import importlib.metadata
import json
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pfdrl_cli.errors import DataError, UsageError
from pfdrl_cli.record import (
    EpisodeBuffer,
    RunWriter,
    next_segment_path,
    open_log,
    quantise_step,
    segment_paths,
    write_summary,
)
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.wire import encode_steps
from pfdrl_cli.rollout import run_policy_episodes
from pfdrl_cli.sim import POLICIES, UavMecEnv, load_scenario

SC = load_scenario("smoke")


def _rollout_raw(sc, env_seeds, first_episode, policy="random", seed=0):
    """Step E envs by hand, keeping every full-precision array the writer is given."""
    E = len(env_seeds)
    env = UavMecEnv(sc, E)
    rng = np.random.default_rng(seed)
    obs = env.reset(env_seeds=env_seeds)
    buf = EpisodeBuffer(sc, E)
    episodes = np.arange(first_episode, first_episode + E)
    buf.begin(episodes, np.asarray(env_seeds), "train", env.uav_xy, env.user_xy)
    raw: dict[str, list[Any]] = {k: [] for k in S.STEP_ARRAYS}
    init = (env.uav_xy.copy(), env.user_xy.copy())
    for _ in range(sc.episode_slots):
        a = POLICIES[policy](obs, sc, rng).astype(np.float32)
        obs, r, _, info = env.step(a)
        buf.add(a, r, info, env.uav_xy, env.user_xy)
        for k, v in (("uav_xy", env.uav_xy), ("user_xy", env.user_xy), ("action", a), ("reward", r)):
            raw[k].append(np.array(v))
        for k in ("rate_bps", "served", "energy_flight_j", "energy_compute_j", "violations"):
            raw[k].append(np.array(info[k]))
    return buf, {k: np.stack(v) for k, v in raw.items()}, init, episodes


def _write_log(
    path: Path, sc=SC, batches=2, E=2, **kw
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[int]]:
    """A log of `batches` x E episodes, train metrics and a checkpoint.

    Returns (raw arrays per batch, summaries, file size after each batch's flush)."""
    raws, summaries, sizes = [], [], []
    with RunWriter(
        path,
        scenario=sc,
        algo="test",
        seed=7,
        config={"lr": 1e-3, "nested": {"a": [1, 2]}},
        command="pytest",
        **kw,
    ) as w:
        for b in range(batches):
            buf, raw, init, eps = _rollout_raw(sc, [100 + b * E + e for e in range(E)], b * E, seed=b)
            summaries += w.write_episodes(buf, wall_s=0.5)
            raws.append(
                {"raw": raw, "init": init, "episodes": eps, "seeds": [100 + b * E + e for e in range(E)]}
            )
            for k in eps:
                w.write_train(int(k), {"critic_loss": [0.1 * k, 0.2], "actor_loss": [-0.5, -0.25 * k], "noise_std": 0.3,
                                       "alpha": [0.7, 0.7], "comm_bytes": 1000 + int(k)})
            sizes.append(path.stat().st_size)
        w.write_checkpoint(
            "ep3",
            {"actor.w": np.arange(12, dtype=np.float32).reshape(3, 4), "step": np.array([3], dtype=np.int64)},
            {"algo": "test", "episode": "3"},
        )
    return raws, summaries, sizes


def _same_episode(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(autouse=True)
def _deterministic(monkeypatch):
    monkeypatch.setenv("PFDRL_DETERMINISTIC_WALLCLOCK", "1")


def test_round_trip_every_field(tmp_path):
    path = tmp_path / "run.mcap"
    raws, summaries, _ = _write_log(path)
    log = open_log(path)
    assert not log.truncated and log.problems == []
    # metadata: every contract key, parsed and validated
    md = log.metadata
    assert md["algo"] == "test" and md["seed"] == 7 and md["command"] == "pytest"
    assert md["config"] == {"lr": 1e-3, "nested": {"a": [1, 2]}}
    assert log.scenario == SC
    for key in ("pfdrl_version", "torch_version", "numpy_version", "created_utc"):
        assert md[key]
    assert md["numpy_version"] == np.__version__
    # the log names the installed distribution's version, not a second copy of it
    assert md["pfdrl_version"] == importlib.metadata.version("pfdrl")
    assert log.topic_counts == {S.STEP_TOPIC: 4 * SC.episode_slots, S.EPISODE_TOPIC: 4, S.TRAIN_TOPIC: 4}
    by_ep = {s["episode"]: s for s in summaries}
    assert [e["episode"] for e in log.episodes()] == [0, 1, 2, 3]
    for b in raws:
        raw, (uav0, user0) = b["raw"], b["init"]
        for e, k in enumerate(b["episodes"]):
            k = int(k)
            want = quantise_step(*(raw[f][:, e] for f in S.STEP_ARRAYS))
            got = log.steps(k, raw=True)
            assert np.array_equal(got["t"], np.arange(SC.episode_slots)) and set(got["episode"]) == {k}
            for f in S.STEP_ARRAYS:
                assert got[f].dtype == want[f].dtype, f
                assert np.array_equal(got[f], want[f]), f
            # actions are float32 and come back bit for bit
            assert np.array_equal(got["action"].view(np.uint32), raw["action"][:, e].view(np.uint32))
            # positions in metres are within half a fixed-point unit of the truth
            m = log.steps(k)
            assert np.max(np.abs(m["user_xy"] - raw["user_xy"][:, e])) <= S.POSITION_M / 2 + 1e-9
            ep = log.episode(k)
            assert (
                ep["env_seed"] == b["seeds"][e] and ep["phase"] == "train" and ep["slots"] == SC.episode_slots
            )
            assert ep["return"] == pytest.approx(raw["reward"][:, e].sum(axis=0), abs=0, rel=1e-15)
            assert ep["return"] == by_ep[k]["return"]
            assert ep["avg_rate_bps"] == float(raw["rate_bps"][:, e].mean()) == by_ep[k]["avg_rate_bps"]
            energy = (raw["energy_flight_j"][:, e] + raw["energy_compute_j"][:, e]).sum(axis=0)
            assert np.allclose(ep["energy_j"], energy, rtol=1e-15) and ep["energy_j"] == by_ep[k]["energy_j"]
            assert ep["violations"] == raw["violations"][:, e].sum(axis=0).tolist()
            # each UAV's own eq 7 term summed in float64, exactly the writer's summary
            e_j = raw["energy_flight_j"][:, e] + raw["energy_compute_j"][:, e]
            own = (raw["rate_bps"][:, e] / SC.rate_max_bps - e_j / SC.energy_max_j
                   - SC.penalty * raw["violations"][:, e]).sum(axis=0)
            assert ep["local_return"] == pytest.approx(own, abs=1e-12)
            assert ep["local_return"] == by_ep[k]["local_return"]
            assert np.allclose(ep["initial_uav_xy"], uav0[e], atol=S.POSITION_M / 2)
            assert np.allclose(ep["initial_user_xy"], user0[e], atol=S.POSITION_M / 2)
            assert ep["wall_s"] == 0.0  # zeroed by PFDRL_DETERMINISTIC_WALLCLOCK
    train = log.train_metrics()
    assert [t["episode"] for t in train] == [0, 1, 2, 3]
    assert train[2] == {
        "episode": 2,
        "critic_loss": [pytest.approx(0.2), 0.2],
        "actor_loss": [-0.5, -0.5],
        "noise_std": 0.3,
        "alpha": [0.7, 0.7],
        "comm_bytes": 1002,
    }
    assert log.checkpoint_names() == ["ep3"]
    tensors, meta = log.load_checkpoint("ep3")
    assert meta == {"algo": "test", "episode": "3"}
    assert np.array_equal(tensors["actor.w"], np.arange(12, dtype=np.float32).reshape(3, 4))
    assert tensors["step"].dtype == np.int64


def test_standard_mcap_reader_decodes_everything(tmp_path):
    """The file is valid for the stock mcap reader (summary, indexes) with the protobuf decoder."""
    path = tmp_path / "run.mcap"
    _write_log(path, foxglove=True)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {S.STEP_TOPIC, S.EPISODE_TOPIC, S.TRAIN_TOPIC, S.SCENE_TOPIC}
        assert all(ch.compression == "zstd" for ch in summary.chunk_indexes)
        n = 0
        for schema, _channel, _message in reader.iter_messages(topics=[S.STEP_TOPIC, S.EPISODE_TOPIC]):
            assert schema is not None and schema.encoding == "protobuf"
            n += 1
        assert n == 4 * SC.episode_slots + 4
        decoded = next(m for _, c, _, m in reader.iter_decoded_messages(topics=[S.STEP_TOPIC]))
        assert len(decoded.user_xy) == 2 * SC.num_users and len(decoded.action) == 2 * SC.num_uavs
        assert [m.name for m in reader.iter_metadata()] == ["pfdrl.run"]
        assert [a.name for a in reader.iter_attachments()] == ["checkpoint/ep3.safetensors"]


def test_log_time_convention(tmp_path):
    path = tmp_path / "run.mcap"
    _write_log(path)
    T = SC.episode_slots
    slot_ns = int(SC.slot_s * 1e9)
    seen = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            seen.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
    Step = S.message_classes()["Step"]
    for lt, pt, data in seen[S.STEP_TOPIC]:
        m = Step.FromString(data)
        assert lt == (m.episode * T + m.t) * slot_ns
        assert pt == 0  # wall clock zeroed
    assert [lt for lt, _, _ in seen[S.EPISODE_TOPIC]] == [(k * T + T - 1) * slot_ns for k in range(4)]


def test_same_seed_gives_byte_identical_files(tmp_path, monkeypatch):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    _write_log(a)
    _write_log(b)
    assert a.read_bytes() == b.read_bytes()
    monkeypatch.delenv("PFDRL_DETERMINISTIC_WALLCLOCK")
    _write_log(c)  # real wall clock: same content, different wall-clock fields only
    assert c.read_bytes() != a.read_bytes()
    la, lc = open_log(a), open_log(c)
    assert [e["return"] for e in la.episodes()] == [e["return"] for e in lc.episodes()]
    assert all(
        np.array_equal(la.steps(k, raw=True)[f], lc.steps(k, raw=True)[f])
        for k in range(4)
        for f in S.STEP_ARRAYS
    )
    assert lc.metadata["created_utc"] != "1970-01-01T00:00:00Z"


def test_truncated_file_at_many_cut_points(tmp_path):
    full = tmp_path / "run.mcap"
    _, _, sizes = _write_log(full, batches=3)
    data = full.read_bytes()
    whole = open_log(full)
    episodes_per_batch = [[0, 1], [2, 3], [4, 5]]
    cut_file = tmp_path / "cut.mcap"
    header_end = None
    cuts = sorted(
        set(np.linspace(1, len(data) - 1, 60).astype(int).tolist() + sizes + [s - 1 for s in sizes])
    )
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        try:
            log = open_log(cut_file)
        except DataError as e:  # cut before the run metadata: nothing usable, one clear error
            assert header_end is None or cut < header_end
            assert str(cut_file) in str(e)
            continue
        header_end = header_end or cut
        assert log.truncated, cut
        got = [e["episode"] for e in log.episodes()]
        done_batches = [b for b, s in enumerate(sizes) if s <= cut]
        must = [k for b in done_batches for k in episodes_per_batch[b]]
        may = (
            must + [k for b in range(len(sizes)) if b not in done_batches for k in episodes_per_batch[b]][:2]
        )
        assert set(must) <= set(got) <= set(may), (cut, got)
        assert got == sorted(got)
        for k in got:  # every episode that comes back is complete and exact
            assert _same_episode(log.episode(k), whole.episode(k))
            a, b = log.steps(k, raw=True), whole.steps(k, raw=True)
            assert all(np.array_equal(a[f], b[f]) for f in S.STEP_ARRAYS)
    assert header_end is not None and header_end < sizes[0]


def test_pickle_checkpoint_is_refused_and_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    proof = tmp_path / "proof"

    class Evil:
        def __init__(self, target: Path) -> None:
            self.target = target

        def __reduce__(self):
            return (open, (str(self.target), "w"))

    # the payload is live: unpickling it really creates its file
    pickle.loads(pickle.dumps(Evil(proof)))
    assert proof.exists()
    path = tmp_path / "run.mcap"
    with RunWriter(path, scenario=SC, algo="test", seed=0, config={}, command="pytest") as w:
        buf, *_ = _rollout_raw(SC, [1], 0)
        w.write_episodes(buf, 0.0)
        w._w.add_attachment(
            create_time=0,
            log_time=0,
            name="checkpoint/evil.safetensors",
            media_type="application/x-safetensors",
            data=pickle.dumps(Evil(marker)),
        )
    log = open_log(path)
    assert log.checkpoint_names() == ["evil"]
    with pytest.raises(DataError, match="not a valid safetensors file") as exc:
        log.load_checkpoint("evil")
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    assert not marker.exists()


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x00" * 7,
        b"\xff" * 64,
        b"\x10\x00\x00\x00\x00\x00\x00\x00not json!!!!!!!",
        b"\x04\x00\x00\x00\x00\x00\x00\x00[1]x",
    ],
)
def test_invalid_safetensors_bytes_give_data_error(payload):
    from pfdrl_cli.record import parse_safetensors

    with pytest.raises(DataError, match="not a valid safetensors"):
        parse_safetensors(payload, "x")


def test_checkpoint_names_cannot_escape(tmp_path):
    with RunWriter(tmp_path / "run.mcap", scenario=SC, algo="t", seed=0, config={}, command="c") as w:
        for bad in ("../evil", "a/b", "", ".hidden", "x" * 200):
            with pytest.raises(ValueError):
                w.write_checkpoint(bad, {"a": np.zeros(1)}, {})


def test_torch_tensors_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    with RunWriter(tmp_path / "run.mcap", scenario=SC, algo="t", seed=0, config={}, command="c") as w:
        w.write_checkpoint("ep0", {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3)}, {"k": "v"})
    t, meta = open_log(tmp_path / "run.mcap").load_checkpoint("ep0")
    assert np.array_equal(t["w"], np.arange(6, dtype=np.float32).reshape(2, 3)) and meta == {"k": "v"}


def test_record_modes(tmp_path):
    counts = {}
    for mode in ("all", "every:2", "summary"):
        p = tmp_path / f"{mode.replace(':', '')}.mcap"
        _write_log(p, record=mode)
        log = open_log(p)
        counts[mode] = log.recorded_episodes()
        assert [e["episode"] for e in log.episodes()] == [0, 1, 2, 3]
        assert [e["steps_recorded"] for e in log.episodes()] == [k in counts[mode] for k in range(4)]
    assert counts == {"all": [0, 1, 2, 3], "every:2": [0, 2], "summary": []}
    with pytest.raises(UsageError):
        RunWriter(
            tmp_path / "x.mcap", scenario=SC, algo="t", seed=0, config={}, command="c", record="every:0"
        )


def test_segments_and_run_directory(tmp_path):
    assert next_segment_path(tmp_path) == tmp_path / "run.mcap"
    _write_log(tmp_path / "run.mcap", batches=1)
    assert next_segment_path(tmp_path) == tmp_path / "run.1.mcap"
    # a resumed run writes the next segment; RunWriter given the directory picks it itself
    with RunWriter(tmp_path, scenario=SC, algo="test", seed=7, config={}, command="resume") as w:
        buf, *_ = _rollout_raw(SC, [200, 201], 2)
        w.write_episodes(buf, 0.0)
        assert w.path == tmp_path / "run.1.mcap"
    assert next_segment_path(tmp_path) == tmp_path / "run.2.mcap"
    (tmp_path / "run.10.mcap").write_bytes(b"")  # ordering is numeric, not lexical
    assert [p.name for p in segment_paths(tmp_path)] == ["run.mcap", "run.1.mcap", "run.10.mcap"]
    (tmp_path / "run.10.mcap").unlink()
    log = open_log(tmp_path)
    assert [e["episode"] for e in log.episodes()] == [0, 1, 2, 3]
    assert log.topic_counts[S.EPISODE_TOPIC] == 4 and log.metadata["command"] == "pytest"
    with pytest.raises(UsageError, match="already exists"):
        RunWriter(tmp_path / "run.mcap", scenario=SC, algo="t", seed=0, config={}, command="c")
    # a resume killed while creating its segment leaves an empty file: the rest stays readable
    (tmp_path / "run.2.mcap").write_bytes(b"")
    log = open_log(tmp_path)
    assert log.truncated and [e["episode"] for e in log.episodes()] == [0, 1, 2, 3]
    assert any("run.2.mcap" in p for p in log.problems)
    (tmp_path / "run.2.mcap").unlink()
    other = load_scenario("smoke", num_users=5)
    with RunWriter(tmp_path, scenario=other, algo="test", seed=7, config={}, command="resume") as w:
        pass
    with pytest.raises(DataError, match="scenario differs"):
        open_log(tmp_path)


def test_writer_finishes_file_on_exception(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with RunWriter(path, scenario=SC, algo="t", seed=0, config={}, command="c") as w:
            buf, *_ = _rollout_raw(SC, [5], 0)
            w.write_episodes(buf, 0.0)
            raise RuntimeError("boom")
    log = open_log(path)
    assert not log.truncated and [e["episode"] for e in log.episodes()] == [0]


def test_buffer_rejects_float64_actions():
    buf = EpisodeBuffer(SC, 1)
    env = UavMecEnv(SC, 1)
    env.reset(env_seeds=[0])
    buf.begin(np.array([0]), np.array([0]), "eval", env.uav_xy, env.user_xy)
    a = np.zeros((1, SC.num_uavs, 2))
    _, r, _, info = env.step(a)
    with pytest.raises(TypeError, match="float32"):
        buf.add(a, r, info, env.uav_xy, env.user_xy)


def test_rollout_is_independent_of_num_envs(tmp_path):
    sc = SC
    outs = []
    for E in (1, 3):
        rng = np.random.default_rng(0)
        with RunWriter(
            tmp_path / f"e{E}.mcap", scenario=sc, algo="nearest", seed=3, config={}, command="c"
        ) as w:
            events = list(
                run_policy_episodes(
                    sc,
                    lambda o, t, rng=rng: POLICIES["nearest"](o, sc, rng),
                    episodes=5,
                    num_envs=E,
                    seed=3,
                    writer=w,
                )
            )
        assert events[-1]["done"] == 5 and events[-1]["total"] == 5
        outs.append([s for ev in events for s in ev["summaries"]])
    assert outs[0] == outs[1]
    # env seeds are those UavMecEnv itself draws from SeedSequence(seed), batch after batch
    env = UavMecEnv(sc, 5, seed=3)
    env.reset()
    assert [s["env_seed"] for s in outs[0]] == env.env_seeds.tolist()


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(0, 4), st.integers(0, 9), st.integers(0, 2**40), st.data())
def test_vectorised_wire_matches_protobuf(R, N, M, ep0, data):
    """encode_steps is byte-identical to upb's SerializeToString for any shapes and values."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    big = data.draw(st.sampled_from([10, 2000, 2**20, 2**32 - 1]))
    q = {
        "uav_xy": rng.integers(0, big, size=(R, N, 2), endpoint=True).astype(np.uint32),
        "user_xy": rng.integers(0, big, size=(R, M, 2), endpoint=True).astype(np.uint32),
        "action": rng.standard_normal((R, N, 2)).astype(np.float32),
        "reward": rng.standard_normal((R, N)).astype(np.float32),
        "rate_bps": (rng.uniform(size=(R, N)) * 1e7).astype(np.float32),
        "served": rng.integers(-1, max(N, 1), size=(R, M)).astype(np.int32),
        "energy_flight_j": rng.uniform(size=(R, N)).astype(np.float32),
        "energy_compute_j": np.zeros((R, N), np.float32),
        "violations": rng.integers(0, 5, size=(R, N)).astype(np.uint32),
    }
    episode = np.full(R, ep0, dtype=np.int64)
    t = np.arange(R)
    Step = S.message_classes()["Step"]
    for i, b in enumerate(encode_steps(episode, t, q)):
        want = Step(episode=int(episode[i]), t=int(t[i]), **{k: v[i].ravel().tolist() for k, v in q.items()})
        assert b == want.SerializeToString()


def test_write_summary_is_atomic(tmp_path, monkeypatch):
    p = write_summary(tmp_path / "r", {"a": np.float64(1.5), "b": np.arange(3)})
    assert json.loads(p.read_text()) == {"a": 1.5, "b": [0, 1, 2]}
    assert sorted(os.listdir(tmp_path / "r")) == ["summary.json"]  # no temp file left behind
    # a write that fails at the last step (the rename) leaves the old summary whole, and no temp file
    from pfdrl_cli.errors import RunFailure

    def no_rename(src: object, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(RunFailure, match="cannot write .*summary.json"):
        write_summary(tmp_path / "r", {"a": 2.0})
    assert json.loads(p.read_text()) == {"a": 1.5, "b": [0, 1, 2]}
    assert sorted(os.listdir(tmp_path / "r")) == ["summary.json"]


@settings(max_examples=25, deadline=None)
@given(st.dictionaries(st.text("abcXYZ._-0123", min_size=1, max_size=6),
                       st.tuples(st.sampled_from(["float32", "float64", "int64", "int32", "int8", "uint8", "bool",
                                                  ">f4", ">i8"]),
                                 st.lists(st.integers(0, 3), max_size=3)),
                       min_size=1, max_size=6),
       st.dictionaries(st.text(min_size=1, max_size=5), st.text(max_size=8), max_size=3))
def test_streamed_safetensors_equal_the_library_bytes(tmp_path_factory: Any, spec: dict[str, Any],
                                                      meta: dict[str, str]) -> None:
    # Resume files are streamed from the tensors' memory (write_safetensors) instead of built by
    # safetensors' save and re-emitted by canonical_safetensors: the bytes must be the same,
    # whatever the dtypes (the library orders tensors by dtype, then name), shapes (empty ones
    # too) and metadata, and the file must load as the arrays.
    from safetensors.numpy import load, save

    from pfdrl_cli.record.writer import canonical_safetensors, write_safetensors

    rng = np.random.default_rng(0)
    arrays = {k: np.asarray(rng.standard_normal(shape) * 50).astype(dtype) for k, (dtype, shape) in spec.items()}
    path = tmp_path_factory.mktemp("st") / "x.safetensors"
    write_safetensors(path, arrays, meta)
    assert path.read_bytes() == canonical_safetensors(save(arrays, metadata=meta))
    loaded = load(path.read_bytes())
    assert set(loaded) == set(arrays) and all(np.array_equal(loaded[k], arrays[k]) for k in arrays)
