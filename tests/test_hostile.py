"""Hostile and oversized input: every case is one `pfdrl: error:` line (exit 1 or 2) before anything
large is allocated or anything is written, and a file pfdrl wrote is never trusted again unchecked.

Resource bombs (a scenario, learner, `--envs` or resume file that implies terabytes), out-of-range
integers, extreme finite scenario values, decompression bombs in logs, resume files with a flipped
bit or hostile metadata and tensors, logs whose `config` is not a training config, results files
with wrong types or NaN, hostile checkpoints, terminal escape sequences in a log's strings, and a
corrupt chunk followed by `--resume`. docs/reliability.md lists what these tests back.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import struct
import tracemalloc
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfdrl_cli.cli import main
from pfdrl_cli.errors import DataError, UsageError

SMOKE = ["--scenario", "smoke", "--preset", "smoke"]


def cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def one_line(code: int, err: str, codes: tuple[int, ...] = (1, 2), *needles: str) -> str:
    """The refusal contract: an allowed exit code and exactly one `pfdrl: error:` line naming the needles."""
    lines = err.strip().splitlines()
    assert code in codes, (code, err)
    assert len(lines) == 1 and lines[0].startswith("pfdrl: error: "), err
    assert "Traceback" not in err and "internal error" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A 2-episode smoke training with checkpoints ep1 and ep2 in its log (read-only for the tests)."""
    d = tmp_path_factory.mktemp("hostile") / "run"
    code, _, err = cli(["train", *SMOKE, "--eval-every", "0", "--episodes", "2", "--checkpoint-every", "1",
                        "--out", str(d), "--json"])
    assert code == 0, err
    return d


def copy_run(run: Path, tmp: Path, name: str = "copy") -> Path:
    dst = tmp / name
    shutil.copytree(run, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def rewrite_resume(path: Path, meta: dict[str, str | None] | None = None,
                   tensors: dict[str, Any] | None = None, checksum: bool = True) -> None:
    """Rewrite a resume file with some metadata values (None: removed) and tensors replaced, its
    checksum recomputed (a hostile file need not be a damaged one)."""
    from safetensors import safe_open

    from pfdrl_cli.record.writer import CHECKSUM_KEY, write_safetensors

    with safe_open(str(path), framework="numpy") as f:
        arrays = {k: f.get_tensor(k) for k in f.keys()}
        old = dict(f.metadata() or {})
    old.pop(CHECKSUM_KEY, None)
    for k, v in (meta or {}).items():
        if v is None:
            old.pop(k, None)
        else:
            old[k] = v
    for k, v in (tensors or {}).items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    write_safetensors(path, arrays, old, checksum=checksum)


def relog(src: Path, dst: Path, metadata: dict[str, str] | None = None,
          extra: tuple[str, list[bytes]] | None = None) -> None:
    """Copy a log record by record into a new, complete MCAP file, its pfdrl.run values replaced;
    `extra`: (topic, messages) added on a JSON channel of their own."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    from pfdrl_cli.record.writer import CHUNK_BYTES

    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, chunk_size=CHUNK_BYTES)  # chunks as pfdrl writes them
        w.start(profile="", library="test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0),
                                                      rec.metadata)
            elif isinstance(rec, Message):
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, {**rec.metadata, **(metadata or {})} if rec.name == "pfdrl.run"
                               else rec.metadata)
        if extra is not None:
            ch = w.register_channel(extra[0], "json", 0, {})
            for t, data in enumerate(extra[1]):
                w.add_message(ch, t, data, t, t)
        w.finish()


# ---------------------------------------------------------------------------------------------
# 1. limits before allocation


BIG_WORLD = 'base = "smoke"\nnum_users = 10000\nepisode_slots = 1000000\n'
BIG_WORLD_SHORT_SLOTS = BIG_WORLD + "slot_s = 0.001\n"

BOMBS = [
    (["train", "--scenario", "big.toml", "--preset", "smoke", "--episodes", "1"], "episode_slots x slot_s"),
    (["train", "--scenario", "short.toml", "--preset", "smoke", "--episodes", "1"], "M=10000 users"),
    (["evaluate", "--policy", "hover", "--scenario", "short.toml", "--episodes", "1"], "1000000 slots"),
    (["train", *SMOKE, "--eval-every", "0", "--episodes", "1", "--buffer-size", "1000000000000"],
     "buffer_size 1000000000000"),
    (["train", *SMOKE, "--eval-every", "0", "--episodes", "1", "--hidden", "200000,200000"], "hidden=200000,200000"),
    (["evaluate", "--policy", "random", "--scenario", "smoke", "--envs", "1000000", "--episodes", "1000000"],
     "--envs must be in [1, 1024]"),
    (["compare", *SMOKE, "--algos", "maddpg", "--seeds", "1000000000000", "--episodes", "2"], "--seeds"),
    (["compare", *SMOKE, "--algos", "maddpg", "--seeds", "2", "--episodes", "2", "--learner",
      "buffer_size=10000000000"], "buffer_size 10000000000"),
    # out-of-range integers: one line, not an overflow further down
    (["train", *SMOKE, "--eval-every", "0", "--episodes", "1", "--seed", str(2**70)], "--seed must be in"),
    (["train", *SMOKE, "--eval-every", "0", "--episodes", str(10**20)], "--episodes must be in"),
    (["evaluate", "--policy", "hover", "--scenario", "smoke", "--episodes", "1", "--seed", str(2**70)],
     "--seed must be in"),
    (["compare", *SMOKE, "--algos", "maddpg", "--seed-list", str(2**70), "--episodes", "2"], "--seed must be in"),
]


@pytest.mark.parametrize("argv,needle", BOMBS, ids=[f"{a[0]}-{n[:24]}" for a, n in BOMBS])
def test_resource_bombs_and_out_of_range_integers_are_one_line_before_anything_is_written(
        tmp_path: Path, monkeypatch, argv: list[str], needle: str):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "big.toml").write_text(BIG_WORLD)
    (tmp_path / "short.toml").write_text(BIG_WORLD_SHORT_SLOTS)
    before = sorted(p.name for p in tmp_path.iterdir())
    code, out, err = cli([*argv, "--out", str(tmp_path / "out")])
    one_line(code, err, (2,), needle)
    assert out == "" and sorted(p.name for p in tmp_path.iterdir()) == before  # no run directory, no file


def test_the_bound_is_the_machines_available_memory_when_it_has_less(monkeypatch):
    from pfdrl_cli import limits
    from pfdrl_cli.learn.config import LearnerConfig
    from pfdrl_cli.sim import load_scenario

    sc, cfg = load_scenario("paper-45"), LearnerConfig()
    limits.check_training(sc, cfg, runs=10, envs=1, episodes=300, seeds=range(10))  # the largest study fits
    monkeypatch.setattr(limits, "available_memory_bytes", lambda: 300 * 2**20)
    limits.check_training(sc, LearnerConfig.from_preset("smoke"), runs=1, envs=1, episodes=300, seeds=[0])
    with pytest.raises(UsageError, match=r"more than the memory this machine has available \(300.0 MiB\)"):
        limits.check_training(sc, cfg, runs=10, envs=1, episodes=300, seeds=range(10))
    monkeypatch.setattr(limits, "available_memory_bytes", lambda: None)  # unknown: pfdrl's own bound
    with pytest.raises(UsageError, match="pfdrl's limit for one process"):
        limits.check_training(sc, LearnerConfig(buffer_size=10**9), runs=1, envs=1, episodes=1, seeds=[0])


def test_a_gpu_learner_is_sized_against_the_gpus_free_memory(monkeypatch):
    from pfdrl_cli import limits
    from pfdrl_cli.learn.config import LearnerConfig
    from pfdrl_cli.sim import load_scenario

    sc, big = load_scenario("paper-45"), dict(buffer_size=10**7)  # a 11 GiB replay buffer
    monkeypatch.setattr(limits, "available_memory_bytes", lambda: 4 * 2**30)  # the host: 4 GiB
    monkeypatch.setattr(limits, "device_memory_bytes", lambda device: 40 * 2**30 if device == "cuda" else None)
    limits.check_training(sc, LearnerConfig(device="cuda", **big), runs=1, envs=1, episodes=1, seeds=[0])
    with pytest.raises(UsageError, match="this machine has available"):
        limits.check_training(sc, LearnerConfig(**big), runs=1, envs=1, episodes=1, seeds=[0])
    with pytest.raises(UsageError, match="the memory cuda has free"):
        limits.check_training(sc, LearnerConfig(device="cuda", buffer_size=10**8), runs=1, envs=1, episodes=1,
                              seeds=[0])


EXTREME = [
    ("area_m = 1e308", "area_m"), ("bandwidth_hz = 1e308", "rate_max_bps"), ("uav_mass_kg = 1e308", "kappa"),
    ("cpu_hz = 1e308", "overflow"), ("uav_speed_max_mps = 1e308", "overflow"), ("altitude_m = 1e308", "overflow"),
    ("altitude_m = 1e-308", "overflow"), ("slot_s = 1e308", "slot_s"), ("penalty = 1e308", "penalty"),
    ("user_power_w = 1e308", "snr_max"), ("gamma_c = 1e308", "energy_max_j"),
    ("cycles_per_bit = 1e308", "energy_max_j"), ("rho0_db = 1e308", "rho0_db"),
    ("user_speed_max_mps = 1e308", "user_speed_max_mps"), ("noise_dbm = 1e308", "noise_dbm"),
]


@pytest.mark.parametrize("line,key", EXTREME, ids=[e[0].split()[0] + e[0][-4:] for e in EXTREME])
def test_extreme_finite_scenario_values_that_overflow_are_refused_at_load(tmp_path: Path, line: str, key: str):
    from pfdrl_cli.sim import load_scenario

    path = tmp_path / "x.toml"  # no hotspots: their drift check would catch the user speed on its own
    path.write_text(f'base = "smoke"\nheterogeneity = 0.0\nhotspots = []\n{line}\n')
    with pytest.raises(UsageError, match=key) as e:
        load_scenario(str(path))
    assert "\n" not in str(e.value)


_FLOATS = ["area_m", "altitude_m", "slot_s", "uav_speed_max_mps", "user_speed_max_mps", "bandwidth_hz", "rho0",
           "user_power_w", "noise_w", "uav_mass_kg", "gamma_c", "cycles_per_bit", "cpu_hz", "psi_m", "phi_m",
           "penalty"]
_magnitudes = st.one_of(st.floats(0, 1e3), st.integers(-320, 308).map(lambda k: 10.0**k),
                        st.integers(-320, 308).map(lambda k: 7.3 * 10.0**k))


@settings(max_examples=150, deadline=None, database=None)
@given(values=st.dictionaries(st.sampled_from(_FLOATS), _magnitudes, min_size=1, max_size=4))
def test_any_scenario_that_loads_simulates_finite_rates_energies_and_rewards(values: dict[str, float]):
    """The safety net of the load-time checks: whatever extreme values pass them step finitely."""
    from pfdrl_cli.sim import UavMecEnv, load_scenario

    try:
        sc = load_scenario("smoke", **values)
    except UsageError as e:
        assert "\n" not in str(e)
        return
    env = UavMecEnv(sc, num_envs=2, seed=0)
    env.reset(env_seeds=np.array([1, 2]))
    rng = np.random.default_rng(0)
    with np.errstate(all="ignore"):
        for _ in range(3):
            _, reward, _, info = env.step(rng.uniform(-1, 1, size=(2, sc.num_uavs, 2)))
            for v in (reward, info["rate_bps"], env.uav_xy, env.user_xy):
                assert np.isfinite(v).all()


def test_a_resume_file_claiming_1e8_episodes_is_refused_before_spawning_them(run: Path, tmp_path: Path):
    d = copy_run(run, tmp_path)
    rewrite_resume(d / "resume.safetensors", {"episodes_spawned": "100000000", "episodes_done": "100000000"})
    code, _, err = cli(["train", "--resume", str(d)])
    one_line(code, err, (1,), "claims 100000000")


def test_restored_seed_streams_continue_exactly_where_the_run_stopped():
    """The episode stream is rebuilt from its spawn count alone (no children created)."""
    from pfdrl_cli.training import _Run

    a, b = _Run(0, 7, Path(".")), _Run(0, 7, Path("."))
    a.next_env_seeds(5)
    b.restore_seed_streams(5, a.noise_rng.bit_generator.state)
    assert np.array_equal(a.next_env_seeds(3), b.next_env_seeds(3))


# ---- decompression bombs: what a log's read allocates is bounded where it is allocated


def _bomb(path: Path, src: Path, chunks: int, data: bytes, per_chunk: int) -> None:
    """A pfdrl header and metadata (from a real log), then `chunks` zstd chunks of `per_chunk`
    identical /pfdrl/step messages each (they compress to almost nothing)."""
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, Message, Metadata
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    from pfdrl_cli.record import schema as S

    with open(src, "rb") as f:
        md = next(r for r in StreamReader(f).records if isinstance(r, Metadata))
    with open(path, "wb") as out:
        w = Writer(out, use_chunking=False, use_statistics=False, use_summary_offsets=False)
        w.start(profile="", library="bomb")
        ch = w.register_channel(S.STEP_TOPIC, "protobuf", w.register_schema(S.full_name("Step"), "protobuf",
                                                                             S.schema_bytes()), {})
        w.add_metadata(md.name, md.metadata)
        one = RecordBuilder()
        Message(channel_id=ch, sequence=0, log_time=0, publish_time=0, data=data).write(one)
        payload = one.end() * per_chunk
        comp = zstandard.ZstdCompressor(level=19).compress(payload)
        rb = RecordBuilder()
        for _ in range(chunks):
            Chunk(compression="zstd", data=comp, message_start_time=0, message_end_time=0,
                  uncompressed_crc=zlib.crc32(payload), uncompressed_size=len(payload)).write(rb)
        out.write(rb.end())


def _peak_open(path: Path) -> tuple[Any, int]:
    from pfdrl_cli.record import open_log

    tracemalloc.start()
    try:
        log = open_log(path)
        return log, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("kind", ["many-tiny-records", "large-kept-messages"])
def test_a_small_log_that_inflates_to_gigabytes_is_cut_at_its_bound_not_held(run: Path, tmp_path: Path, kind: str):
    # many-tiny-records: 40 chunks of 100 bytes, each 33,000 messages (1 MiB) inflated: 1.3 million
    # records from 5 KB. large-kept-messages: 100 chunks each one 1 MiB step message of zeros.
    path = tmp_path / "bomb.mcap"
    if kind == "many-tiny-records":
        _bomb(path, run / "run.mcap", 40, b"\x08\x01", (1 << 20) // 33)
    else:
        big = b"\xc2\x3e\x80\x80\x40" + bytes(1 << 20)  # field 1000 (unknown, kept by protobuf): 1 MiB of zeros
        _bomb(path, run / "run.mcap", 100, big, 1)
    assert path.stat().st_size < 40_000
    log, peak = _peak_open(path)
    assert log.truncated and "decompression bomb" in " ".join(log.problems)
    assert peak < 40 * 2**20, f"reading a {path.stat().st_size}-byte log held {peak / 2**20:.0f} MiB"
    code, out, err = cli(["info", str(path), "--json"])
    assert code == 0 and json.loads(out)["truncated"] is True


def test_a_highly_compressible_log_pfdrl_could_write_reads_whole(run: Path, tmp_path: Path):
    """A still world's scenes inflate ~470-fold: the bounds are on what is allocated, not on a
    chunk's ratio (a 200-fold ratio limit refused such a log as corrupt)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from pfdrl_cli.record import open_log

    path = tmp_path / "still.mcap"
    scene = '{"t": %d, "entities": [' + ", ".join(['{"x": 100.0, "y": 50.0, "kind": "user"}'] * 100) + "]}"
    relog(run / "run.mcap", path, extra=("/foxglove/scene", [(scene % t).encode() for t in range(2000)]))
    with open(path, "rb") as f:
        ratios = [c.uncompressed_size / len(c.data) for c in StreamReader(f, emit_chunks=True).records
                  if isinstance(c, Chunk)]
    assert max(ratios) > 400  # a 4 MiB chunk this compressible was past the old 200x (+1 MiB) limit
    log = open_log(path)
    assert not log.truncated and log.problems == []
    assert log.topic_counts["/foxglove/scene"] == 2000 and [e["episode"] for e in log.episodes()] == [0, 1]


# ---------------------------------------------------------------------------------------------
# 2. integrity of resume files


def test_every_resume_file_carries_a_checksum_of_the_rest_of_the_file(run: Path):
    from safetensors import safe_open

    from pfdrl_cli.record.writer import CHECKSUM_KEY
    from pfdrl_cli.training import _verify_resume

    with safe_open(str(run / "resume.safetensors"), framework="numpy") as f:
        digest = (f.metadata() or {})[CHECKSUM_KEY]
    assert digest.startswith("sha256:") and len(digest) == 7 + 64
    assert _verify_resume(run / "resume.safetensors")["episodes_done"] == "2"


def _flip(path: Path, at: int) -> None:
    b = bytearray(path.read_bytes())
    b[at] ^= 0x01
    path.write_bytes(bytes(b))


@pytest.mark.parametrize("where", ["a weight", "the replay buffer", "a metadata value", "a tensor's shape"])
def test_a_flipped_bit_in_a_resume_file_is_refused_naming_the_checkpoint_to_fall_back_to(
        run: Path, tmp_path: Path, where: str):
    d = copy_run(run, tmp_path)
    path = d / "resume.safetensors"
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    if where in ("a weight", "the replay buffer"):
        key = "actor.eval.w0" if where == "a weight" else "buffer.state"
        start, end = header[key]["data_offsets"]
        at = 8 + n + (start + end) // 2
    elif where == "a metadata value":
        at = data.index(b'"episodes_done":"2"') + len('"episodes_done":"')  # "2" -> "3": still valid JSON
    else:
        at = data.index(b'"shape":[1,', data.index(b'"actor.eval.w0"')) + len('"shape":[')  # 1 -> 0
    _flip(path, at)
    code, out, err = cli(["train", "--resume", str(d), "--episodes", "3"])
    line = one_line(code, err, (1,), "fails its checksum", "ep2", f"pfdrl evaluate {d} --checkpoint ep2")
    assert "resume.safetensors" in line
    assert sorted(p.name for p in d.glob("run*.mcap")) == ["run.mcap"]  # nothing trained, no segment added


def test_a_resume_file_from_before_pfdrl_0_2_without_a_checksum_still_resumes(run: Path, tmp_path: Path):
    d = copy_run(run, tmp_path)
    rewrite_resume(d / "resume.safetensors", checksum=False)
    code, out, err = cli(["train", "--resume", str(d), "--episodes", "3", "--json"])
    assert code == 0, err
    assert json.loads(out)["episodes"] == 3


# ---------------------------------------------------------------------------------------------
# 3. every hostile input is one line


HOSTILE_RESUME_META = [
    {"episodes_done": "abc"}, {"episodes_done": "-1"}, {"episodes_done": "1e3"}, {"episodes_done": None},
    {"env_steps": "²"}, {"checkpoint": "../../etc/passwd"}, {"checkpoint": None}, {"noise_rng": "[]"},
    {"noise_rng": "{}"}, {"noise_rng": '{"bit_generator": "PCG64", "state": 5}'}, {"noise_rng": "[[[[" * 2000},
    {"episodes_spawned": "99999999999999999999"},
]


@pytest.mark.parametrize("meta", HOSTILE_RESUME_META, ids=[str(m)[:40] for m in HOSTILE_RESUME_META])
def test_hostile_resume_metadata_is_one_line(run: Path, tmp_path: Path, meta: dict[str, str | None]):
    d = copy_run(run, tmp_path)
    rewrite_resume(d / "resume.safetensors", meta)
    code, _, err = cli(["train", "--resume", str(d), "--episodes", "3"])
    one_line(code, err, (1,), "resume")


def _resume_tensor_cases(run: Path) -> dict[str, dict[str, Any]]:
    from safetensors import safe_open

    with safe_open(str(run / "resume.safetensors"), framework="numpy") as f:
        w0, c0, size = f.get_tensor("actor.eval.w0"), f.get_tensor("critic.eval.w1"), f.get_tensor("buffer.size")
    nan = c0.copy()
    nan.flat[0] = np.nan
    return {
        "transposed weight": {"actor.eval.w0": np.ascontiguousarray(np.swapaxes(w0, -1, -2))},
        "scalar weight": {"actor.eval.w0": np.float32(1.0)},
        "missing weight": {"actor.eval.w0": None},
        "nan weight": {"critic.eval.w1": nan},
        "huge buffer size": {"buffer.size": np.asarray(10**12, dtype=size.dtype)},
        "config not json": {"meta.config": np.frombuffer(b"\xff\xfe{", dtype=np.uint8).copy()},
        "config a list": {"meta.config": np.frombuffer(b"[1, 2]", dtype=np.uint8).copy()},
    }


@pytest.mark.parametrize("case", ["transposed weight", "scalar weight", "missing weight", "nan weight",
                                  "huge buffer size", "config not json", "config a list"])
def test_hostile_resume_tensors_are_one_line_and_non_finite_weights_are_refused(run: Path, tmp_path: Path, case: str):
    d = copy_run(run, tmp_path)
    rewrite_resume(d / "resume.safetensors", tensors=_resume_tensor_cases(run)[case])
    code, _, err = cli(["train", "--resume", str(d), "--episodes", "3"])
    line = one_line(code, err, (1, 2))
    if case == "nan weight":
        assert "non-finite" in line and "ep2" in line


def _log_cases(run: Path) -> dict[str, dict[str, str]]:
    return {"config {}": {"config": "{}"}, "config a list": {"config": "[1, 2]"},
            "learner a list": {"config": json.dumps({"learner": [], "train": {}})},
            "train types": {"config": json.dumps({**json.loads(_metadata(run)["config"]),
                                                  "train": {"episodes": "many"}})},
            "scenario a list": {"scenario": "[]"}, "seed huge": {"seed": str(2**70)}}


def _metadata(run: Path) -> dict[str, str]:
    from pfdrl_cli.record.reader import read_run_metadata

    return read_run_metadata(run / "run.mcap")


@pytest.mark.parametrize("case", ["config {}", "config a list", "learner a list", "train types", "scenario a list",
                                  "seed huge"])
def test_a_logs_metadata_that_is_not_a_training_config_is_one_line(run: Path, tmp_path: Path, case: str):
    d = copy_run(run, tmp_path)
    relog(run / "run.mcap", d / "run.mcap", _log_cases(run)[case])
    # info and evaluate may find what they need (evaluate reads only the learner table): exit 0, or
    # one line; train --resume reads every table of the config, so each case is refused
    for argv in (["info", str(d), "--json"], ["replay", str(d), "--verify"],
                 ["evaluate", str(d), "--episodes", "1", "--out", str(tmp_path / "ev")]):
        code, _, err = cli(argv)
        if code:
            one_line(code, err, (1, 2))
    code, _, err = cli(["train", "--resume", str(d), "--episodes", "3"])
    one_line(code, err, (1, 2))


def test_a_logs_scenario_too_large_to_simulate_is_refused_before_it_is_built(run: Path, tmp_path: Path):
    """A shared log's world is data too: evaluate, replay --verify and train --resume size it first."""
    d = copy_run(run, tmp_path)
    scenario = {**json.loads(_metadata(run)["scenario"]), "num_users": 10000, "episode_slots": 1000000,
                "slot_s": 0.001}
    relog(run / "run.mcap", d / "run.mcap", {"scenario": json.dumps(scenario)})
    for argv in (["replay", str(d), "--verify"], ["train", "--resume", str(d), "--episodes", "3"]):
        code, _, err = cli(argv)
        one_line(code, err, (1, 2), "M=10000 users")
    code, _, err = cli(["evaluate", str(d), "--episodes", "1", "--out", str(tmp_path / "e")])
    one_line(code, err, (1, 2))  # its checkpoint no longer fits the world, or the world is too large


def _results(tmp_path: Path, run: Path) -> dict[str, Any]:
    from pfdrl_cli.analysis.grid import Cell, write_results
    from pfdrl_cli.record import open_log

    d = tmp_path / "res"
    d.mkdir()
    cell = Cell("smoke", "smoke", None, None, "maddpg", None, 0, 2, "smoke")
    return json.loads(write_results(d, cell, open_log(run).episodes(), 1.0, {}).read_text())


RESULTS_EDITS: list[tuple[str, Any]] = [
    ("return", [[float("nan"), 1.0], [1.0, 1.0]]), ("return", [[float("inf"), 1.0], [1.0, 1.0]]),
    ("return", "many"), ("return", [[1.0], [1.0, 2.0]]), ("avg_rate_bps", [1.0]), ("energy_j", None),
    ("violations", [[0.5, 0], [0, 0]]), ("wall_s", "long"), ("wall_s", float("nan")), ("cell.seed", "zero"),
    ("cell.seed", -3), ("cell.alpha", "high"), ("cell.episodes", True), ("cell.algo", ["maddpg"]),
    ("cell", [1, 2]), ("local_return", [[float("nan"), 0.0], [0.0, 0.0]]),
]


@pytest.mark.parametrize("key,value", RESULTS_EDITS, ids=[f"{k}={str(v)[:16]}" for k, v in RESULTS_EDITS])
def test_compare_from_results_files_with_wrong_types_or_nan_is_one_line(run: Path, tmp_path: Path, key: str,
                                                                       value: Any):
    d = _results(tmp_path, run)
    if key.startswith("cell."):
        d["cell"][key[5:]] = value
    else:
        d[key] = value
    path = tmp_path / "res" / "results.json"
    path.write_text(json.dumps(d))  # json writes NaN and Infinity as Python reads them back
    code, _, err = cli(["compare", "--from", str(path), "--no-figures", "--out", str(tmp_path / "report")])
    one_line(code, err, (1, 2), "results.json")


CHECKPOINT_CASES = ["transposed", "scalar weight", "scalar bias", "nan weight", "inf bias", "missing layer",
                    "config a list"]


@pytest.mark.parametrize("case", CHECKPOINT_CASES)
def test_hostile_checkpoints_are_one_line_and_non_finite_weights_are_refused_at_load(run: Path, tmp_path: Path,
                                                                                    case: str):
    from pfdrl_cli.record import RunWriter, open_log

    src = open_log(run)
    arrays, meta = src.load_checkpoint("ep2")
    w0 = arrays["actor.eval.w0"]
    edit: dict[str, Any] = {
        "transposed": {"actor.eval.w0": np.ascontiguousarray(np.swapaxes(w0, -1, -2))},
        "scalar weight": {"actor.eval.w0": np.float32(1.0)}, "scalar bias": {"actor.eval.b0": np.float32(1.0)},
        "nan weight": {"actor.eval.w0": np.where(np.arange(w0.size).reshape(w0.shape) == 0, np.nan, w0)},
        "inf bias": {"actor.eval.b1": np.full_like(arrays["actor.eval.b1"], np.inf)},
        "missing layer": {"actor.eval.w1": None},
        "config a list": {"meta.config": np.frombuffer(b'{"config": [1]}', dtype=np.uint8).copy()},
    }[case]
    tensors = {k: v for k, v in {**arrays, **edit}.items() if v is not None}
    md = src.metadata
    path = tmp_path / "hostile.mcap"
    with RunWriter(path, scenario=src.scenario, algo=md["algo"], seed=md["seed"], config=md["config"],
                   command="test") as w:
        w.write_checkpoint("ep2", tensors, meta)
    code, out, err = cli(["evaluate", str(path), "--episodes", "1", "--out", str(tmp_path / "ev"), "--json"])
    line = one_line(code, err, (1,))
    if case in ("nan weight", "inf bias"):
        assert "non-finite" in line  # refused at load, not evaluated into a return
    with pytest.raises(DataError) if case in ("nan weight", "inf bias") else contextlib.nullcontext():
        open_log(path).load_checkpoint("ep2")


EVIL = "\x1b]0;pwned\x07\x1b[2J\x1b[31mred\u202e[bold]x[/bold]\nforged line"


def test_info_and_replay_show_a_logs_control_characters_as_escapes(run: Path, tmp_path: Path, monkeypatch):
    from pfdrl_cli.commands import common
    from pfdrl_cli.record import RunWriter, open_log
    from pfdrl_cli.rollout import run_policy_episodes
    from pfdrl_cli.sim import POLICIES

    # rich wraps table cells at the width: one value, one line (the consoles were made at import)
    monkeypatch.setattr(common.stdout, "width", 1000)
    src = open_log(run)
    path = tmp_path / "evil.mcap"
    rng = np.random.default_rng(0)
    with RunWriter(path, scenario=src.scenario, algo="hover", seed=0, config={"command": EVIL},
                   command=EVIL) as w:
        for _ in run_policy_episodes(src.scenario, lambda o, t: POLICIES["hover"](o, src.scenario, rng), episodes=1,
                                     num_envs=1, seed=0, writer=w, phase=EVIL):
            pass
    shown = EVIL.replace("\x1b", "\\x1b").replace("\x07", "\\x07").replace("\u202e", "\\u202e").replace(
        "\n", "\\n")  # what the escapes read as, '[bold]' included (never rich markup)
    for argv in (["info", str(path)], ["replay", str(path), "--no-animate"]):
        code, out, err = cli(argv)
        assert code == 0, err
        assert not {"\x1b", "\x07", "\u202e"} & set(out), argv  # no sequence reaches the terminal
        assert shown in out, (argv, out)
        assert not any(line.strip().startswith("forged line") for line in out.splitlines())


def test_an_error_line_never_carries_a_files_control_characters(monkeypatch, tmp_path: Path):
    import pfdrl_cli.record

    def hostile(path: Any) -> Any:  # a reader's error quoting what a file holds (a topic, a name)
        raise DataError(f"{path}: topic {EVIL}")

    monkeypatch.setattr(pfdrl_cli.record, "open_log", hostile)
    code, _, err = cli(["info", str(tmp_path)])
    line = one_line(code, err, (1,))
    assert not {"\x1b", "\x07", "\u202e"} & set(err)
    assert "\\x1b]0;pwned\\x07" in line and "\\nforged line" in line


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    """(start, end) byte offsets of each chunk record of a log."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    spans, last = [], 8
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            end = f.tell()
            if isinstance(rec, Chunk):
                spans.append((last, end))
            last = end
    return spans


def test_a_corrupt_chunk_then_resume_is_refused_in_one_line_not_a_silent_gap(tmp_path: Path):
    d = tmp_path / "run"
    code, _, err = cli(["train", *SMOKE, "--eval-every", "0", "--episodes", "4", "--checkpoint-every", "4",
                        "--out", str(d), "--json"])
    assert code == 0, err
    spans = _chunk_spans(d / "run.mcap")
    assert len(spans) >= 3
    start, end = spans[1]  # a chunk written after episode 0's
    _flip(d / "run.mcap", (start + end) // 2)
    from pfdrl_cli.record import open_log

    have = [e["episode"] for e in open_log(d).episodes()]
    assert have and have[-1] < 3  # the corruption cut episodes the resume file (ep4) holds
    code, out, err = cli(["train", "--resume", str(d), "--episodes", "6", "--json"])
    line = one_line(code, err, (1,), "lacks episodes", "gap")
    assert f"{have[-1] + 1}-3" in line or f"lacks episodes {have[-1] + 1}" in line
    assert sorted(p.name for p in d.glob("run*.mcap")) == ["run.mcap"]  # no segment was added
