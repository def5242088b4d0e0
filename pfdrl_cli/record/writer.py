"""RunWriter: one MCAP segment of a run (docs/log-format.md), written as episodes finish.

Crash behaviour: every `write_episodes` call ends by finishing the open zstd chunk, flushing the
file object and fsync-ing it, so a process killed at any moment (kill -9) leaves a file whose
chunks up to the last finished batch of episodes are complete; the reader scans such a file
forwards and reports it as truncated. Only the episodes in flight (and the training metrics
written after the last `write_episodes`) are lost.

Time: every message's `log_time` is the run's wall-clock origin (`log_time_origin_ns` in the
metadata: the start of the run's first segment, in whole seconds) plus the simulated time of its
slot, so viewers show real dates while `log_time - origin` is the simulated time exactly.

Determinism: the same seed and actions give a byte-identical file apart from wall-clock fields
(`publish_time`, `created_utc`, `log_time_origin_ns` and so every `log_time`, `wall_s`, attachment
`create_time`); with PFDRL_DETERMINISTIC_WALLCLOCK=1 (or `deterministic_wallclock=True`) those are
zeroed too.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import struct
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer

from pfdrl_cli import __version__
from pfdrl_cli.atomic import atomic_write, atomic_write_parts
from pfdrl_cli.errors import RunFailure, UsageError
from pfdrl_cli.jsonutil import json_default
from pfdrl_cli.record import foxglove as fox
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.wire import encode_steps
from pfdrl_cli.sim.scenario import Scenario

DETERMINISTIC_ENV = "PFDRL_DETERMINISTIC_WALLCLOCK"
SEGMENT_RE = re.compile(r"^run(?:\.(\d+))?\.mcap$")
_CHECKPOINT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
# Larger chunks compress better; 4 MiB holds ~16 paper-45 episodes and is still cheap to rewrite.
CHUNK_BYTES = 4 * 1024 * 1024


# ---------------------------------------------------------------------------------------------
# run directory helpers


def segment_index(path: Path) -> int | None:
    """run.mcap -> 0, run.3.mcap -> 3, anything else -> None."""
    m = SEGMENT_RE.match(path.name)
    if not m:
        return None
    return int(m.group(1)) if m.group(1) else 0


def segment_paths(run_dir: str | Path) -> list[Path]:
    """The run's MCAP segments in order: run.mcap, run.1.mcap, run.2.mcap, ..."""
    d = Path(run_dir)
    found = [(segment_index(p), p) for p in d.iterdir() if p.is_file() and segment_index(p) is not None]
    return [p for _, p in sorted(found, key=lambda ip: ip[0] or 0)]


def next_segment_path(run_dir: str | Path) -> Path:
    """Where the next segment of a run goes: run.mcap, then run.1.mcap, run.2.mcap, ..."""
    d = Path(run_dir)
    existing = [segment_index(p) for p in segment_paths(d)] if d.is_dir() else []
    if not existing:
        return d / "run.mcap"
    return d / f"run.{max(i or 0 for i in existing) + 1}.mcap"


def write_summary(run_dir: str | Path, data: Mapping[str, Any]) -> Path:
    """Write `summary.json` atomically (temp file in the same directory + os.replace)."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    text = json.dumps(dict(data), indent=2, sort_keys=True, default=json_default) + "\n"
    return atomic_write(d / "summary.json", text)


def config_json(config: Mapping[str, Any]) -> str:
    """Canonical JSON of a config (sorted keys) so equal configs give equal bytes."""
    return json.dumps(dict(config), sort_keys=True, separators=(",", ":"), default=json_default)


def parse_record_mode(record: str) -> int | None:
    """ "all" -> 1, "every:K" -> K, "summary" -> None (no step messages)."""
    if record == "all":
        return 1
    if record == "summary":
        return None
    if record.startswith("every:"):
        try:
            k = int(record.split(":", 1)[1])
        except ValueError:
            k = 0
        if k >= 1:
            return k
    raise UsageError(f"--record must be all, every:K (K >= 1) or summary (got {record!r})")


def wallclock_is_deterministic() -> bool:
    """PFDRL_DETERMINISTIC_WALLCLOCK=1: zero every wall-clock field (for byte-comparing logs)."""
    return os.environ.get(DETERMINISTIC_ENV, "") not in ("", "0")


def _torch_version() -> str:
    torch = sys.modules.get("torch")  # never import torch here: record is used by torch-free commands
    if torch is not None:
        return str(torch.__version__)
    try:
        from importlib.metadata import version

        return version("torch")
    except Exception:
        return "none"


def canonical_safetensors(data: bytes) -> bytes:
    """Re-emit a safetensors header with sorted keys: the library writes `__metadata__` in hash
    order, which would make two identical runs' files differ. Tensor bytes are untouched (their
    offsets are relative to the end of the header); the header is space-padded to 8 bytes as
    safetensors itself does."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return b"".join((struct.pack("<Q", len(text)), text, memoryview(data)[8 + n :]))  # one copy, not two


# The metadata key of a safetensors file's checksum (resume files, since pfdrl 0.2): "sha256:<hex>"
# of the header as written without this key (canonical JSON, no padding, and no `__metadata__`
# if that leaves it empty), then every tensor byte in file order (`safetensors_digest`).
CHECKSUM_KEY = "checksum"


def safetensors_digest(header: Mapping[str, Any], data: Iterator[bytes | memoryview] | list[Any]) -> str:
    """The CHECKSUM_KEY value of a safetensors file with this header (without the key) and tensor bytes."""
    h = hashlib.sha256(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
    for part in data:
        h.update(part)
    return "sha256:" + h.hexdigest()


def write_safetensors(path: Path, arrays: Mapping[str, np.ndarray], metadata: Mapping[str, str],
                      what: str = "", *, checksum: bool = False) -> Path:
    """Atomically write `canonical_safetensors(save(arrays, metadata))` (one array or more) to
    `path`, streamed: the header, then each array's bytes straight from its memory, so no copy
    of the file is built. `checksum`: add CHECKSUM_KEY to the metadata, a digest of the rest of
    the file (one more pass over the arrays' memory, ~0.1 s per 50 MB), which loading checks.

    A resume file holds a run's replay buffer (~49 MB at paper-45 after 300 episodes); building it
    in memory and re-emitting its header took two such copies at every checkpoint. The tensor
    order and dtype names are the library's own, read off a `save` of one-element stand-ins
    (it orders by dtype, then name), so the bytes are those of `canonical_safetensors(save(...))`
    for C-contiguous arrays (tests/test_record.py checks it; the library's numpy `save` copies a
    non-contiguous array's memory as it lies, this writes its values).
    """
    from safetensors.numpy import save

    # C order and little-endian, as the format stores them (0-d stays 0-d; native x86 arrays are not copied)
    arrays = {str(k): np.require(v, requirements="C") for k, v in arrays.items()}
    arrays = {k: v.astype(v.dtype.newbyteorder("<"), copy=False) for k, v in arrays.items()}
    probe = canonical_safetensors(save({k: np.zeros(1, v.dtype) for k, v in arrays.items()}, metadata=dict(metadata)))
    (n,) = struct.unpack("<Q", probe[:8])
    layout = json.loads(probe[8 : 8 + n])
    order = sorted(arrays, key=lambda k: layout[k]["data_offsets"][0])
    header: dict[str, Any] = {"__metadata__": layout["__metadata__"]} if "__metadata__" in layout else {}
    offset = 0
    for k in order:
        header[k] = {"dtype": layout[k]["dtype"], "shape": list(arrays[k].shape),
                     "data_offsets": [offset, offset + arrays[k].nbytes]}
        offset += arrays[k].nbytes
    data = [arrays[k].reshape(-1).view(np.uint8).data for k in order]
    if checksum:
        digest = safetensors_digest(header, data)
        header["__metadata__"] = {**header.get("__metadata__", {}), CHECKSUM_KEY: digest}
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    parts: list[bytes | memoryview] = [struct.pack("<Q", len(text)), text, *data]
    return atomic_write_parts(path, parts, what)


# ---------------------------------------------------------------------------------------------


class EpisodeBuffer:
    """Slot arrays of E concurrent episodes, accumulated at full precision until written.

    Arrays are [T, E, ...] (slot-major, as the environment produces them); quantisation to the
    logged precision happens once per batch in `RunWriter.write_episodes`.
    """

    def __init__(self, scenario: Scenario, num_envs: int) -> None:
        self.scenario = scenario
        self.num_envs = E = int(num_envs)
        T, N, M = scenario.episode_slots, scenario.num_uavs, scenario.num_users
        self.capacity = T
        self.uav_xy = np.zeros((T, E, N, 2))
        self.user_xy = np.zeros((T, E, M, 2))
        self.action = np.zeros((T, E, N, 2), dtype=np.float32)
        self.reward = np.zeros((T, E, N))
        self.rate_bps = np.zeros((T, E, N))
        self.served = np.zeros((T, E, M), dtype=np.int64)
        self.energy_flight_j = np.zeros((T, E, N))
        self.energy_compute_j = np.zeros((T, E, N))
        self.violations = np.zeros((T, E, N), dtype=np.int64)
        self.episodes = np.zeros(E, dtype=np.int64)
        self.env_seeds = np.zeros(E, dtype=np.int64)
        self.initial_uav_xy = np.zeros((E, N, 2))
        self.initial_user_xy = np.zeros((E, M, 2))
        self.phase = "train"
        self.trained_episodes: int | None = None  # set for greedy evaluations during training
        self.worlds = np.zeros(E, dtype=np.int64)
        self.t = 0
        self._begun = False

    def _check(self, name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(a)
        if a.shape != shape:
            raise ValueError(f"EpisodeBuffer: {name} must have shape {shape}, got {a.shape}")
        return a

    def begin(
        self, episodes: np.ndarray, env_seeds: np.ndarray, phase: str, uav_xy: np.ndarray, user_xy: np.ndarray,
        trained_episodes: int | None = None,
    ) -> None:
        """Start E episodes: their numbers, env seeds, phase ("train"/"eval") and initial positions.

        `trained_episodes` K: the E episodes are greedy evaluations during training, `episodes`
        their standard evaluation worlds w; they are numbered `schema.eval_episode_number(K, w)`.
        """
        E, N, M = self.num_envs, self.scenario.num_uavs, self.scenario.num_users
        self.episodes = self._check("episodes", episodes, (E,)).astype(np.int64)
        self.trained_episodes = None if trained_episodes is None else int(trained_episodes)
        if self.trained_episodes is not None:
            if self.episodes.min() < 0 or self.episodes.max() >= S.EVAL_WORLDS_MAX:
                raise ValueError(f"EpisodeBuffer: evaluation worlds must be in 0..{S.EVAL_WORLDS_MAX - 1}")
            self.worlds = self.episodes.copy()
            self.episodes = S.eval_episode_number(self.trained_episodes, 0) + self.worlds
        else:
            self.worlds = np.zeros(E, dtype=np.int64)
        self.env_seeds = self._check("env_seeds", env_seeds, (E,)).astype(np.int64)
        if len(set(self.episodes.tolist())) != E or self.episodes.min() < 0:
            raise ValueError("EpisodeBuffer: episode numbers must be distinct and >= 0")
        self.phase = str(phase)
        self.initial_uav_xy = self._check("uav_xy", uav_xy, (E, N, 2)).astype(np.float64, copy=True)
        self.initial_user_xy = self._check("user_xy", user_xy, (E, M, 2)).astype(np.float64, copy=True)
        self.t = 0
        self._begun = True

    def add(
        self,
        action: np.ndarray,
        reward: np.ndarray,
        info: Mapping[str, Any],
        uav_xy: np.ndarray,
        user_xy: np.ndarray,
    ) -> None:
        """One slot: the float32 action given to env.step, its reward, info, and the new positions."""
        if not self._begun:
            raise RuntimeError("EpisodeBuffer.add before begin()")
        if self.t >= self.capacity:
            raise RuntimeError(f"EpisodeBuffer: more than episode_slots = {self.capacity} slots added")
        E, N, M = self.num_envs, self.scenario.num_uavs, self.scenario.num_users
        action = np.asarray(action)
        if action.dtype != np.float32:
            # the log's exactness contract: what is logged is exactly what env.step received
            raise TypeError(
                f"EpisodeBuffer: action must be float32 (got {action.dtype}); cast before env.step"
            )
        t = self.t
        self.action[t] = self._check("action", action, (E, N, 2))
        self.reward[t] = self._check("reward", reward, (E, N))
        self.rate_bps[t] = self._check("rate_bps", info["rate_bps"], (E, N))
        self.served[t] = self._check("served", info["served"], (E, M))
        self.energy_flight_j[t] = self._check("energy_flight_j", info["energy_flight_j"], (E, N))
        self.energy_compute_j[t] = self._check("energy_compute_j", info["energy_compute_j"], (E, N))
        self.violations[t] = self._check("violations", info["violations"], (E, N))
        self.uav_xy[t] = self._check("uav_xy", uav_xy, (E, N, 2))
        self.user_xy[t] = self._check("user_xy", user_xy, (E, M, 2))
        self.t += 1

    @property
    def slots(self) -> int:
        return self.t


class RunWriter:
    """Writes one MCAP segment; use as a context manager (the file is always finished)."""

    def __init__(
        self,
        path: str | Path,
        *,
        scenario: Scenario,
        algo: str,
        seed: int,
        config: Mapping[str, Any],
        command: str,
        record: str = "all",
        foxglove: bool = False,
        fsync: bool = True,
        deterministic_wallclock: bool | None = None,
    ) -> None:
        p = Path(path)
        if p.is_dir():
            p = next_segment_path(p)
        self.path = p
        self.scenario = scenario
        self.algo = algo
        self.seed = int(seed)
        self.record = record
        self._every = parse_record_mode(record)
        self.foxglove = bool(foxglove)
        self._fsync = fsync
        self._zero_wall = (
            wallclock_is_deterministic() if deterministic_wallclock is None else bool(deterministic_wallclock)
        )
        self._slot_ns = int(round(scenario.slot_s * 1e9))
        self._last_log_time = 0
        self._seq: dict[int, int] = {}
        self._closed = False
        self.counts = {S.STEP_TOPIC: 0, S.EPISODE_TOPIC: 0, S.TRAIN_TOPIC: 0, S.SCENE_TOPIC: 0}
        self.checkpoints: list[str] = []
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(p, "xb")  # never overwrite a segment
        except FileExistsError:
            raise UsageError(f"{p}: already exists (a run segment is never overwritten)") from None
        except OSError as e:
            raise RunFailure(f"cannot create {p}: {e.strerror or e}") from None
        self._failed = False
        self._flushed_episodes = 0  # episodes on disk at the last successful flush
        try:
            with self._io():
                self._start(config, command)
        except BaseException:
            # nothing of the run is in the file yet: remove it so the same --out can be used again
            with contextlib.suppress(OSError):
                self._file.close()
            with contextlib.suppress(OSError):
                p.unlink()
            raise

    def _start(self, config: Mapping[str, Any], command: str) -> None:
        """Header, schemas, channels and the pfdrl.run metadata, flushed (so a crash leaves a pfdrl log)."""
        p, scenario, algo, record = self.path, self.scenario, self.algo, self.record
        self._classes = S.message_classes()
        self._w = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=f"pfdrl/{__version__}")
        sid = self._w.register_schema(S.full_name("Step"), "protobuf", S.schema_bytes())
        eid = self._w.register_schema(S.full_name("Episode"), "protobuf", S.schema_bytes())
        tid = self._w.register_schema(S.full_name("Train"), "protobuf", S.schema_bytes())
        units = {"position_unit": S.POSITION_UNIT, "position_m_per_unit": repr(S.POSITION_M)}
        self._ch_step = self._w.register_channel(
            S.STEP_TOPIC,
            "protobuf",
            sid,
            {**units, "float_fields": "action reward rate_bps energy_flight_j energy_compute_j: float32"},
        )
        self._ch_episode = self._w.register_channel(S.EPISODE_TOPIC, "protobuf", eid, units)
        self._ch_train = self._w.register_channel(S.TRAIN_TOPIC, "protobuf", tid, {})
        self._ch_scene = 0
        if self.foxglove:
            fid = self._w.register_schema(fox.SCHEMA_NAME, "protobuf", fox.schema_bytes())
            self._ch_scene = self._w.register_channel(S.SCENE_TOPIC, "protobuf", fid, {})
        seg = segment_index(p)
        start_ns = self._now_ns()
        self._origin_ns = self._log_time_origin(start_ns, seg)
        self._last_log_time = self._origin_ns  # a checkpoint before any message sits at the origin
        self._w.add_metadata(
            S.METADATA_NAME,
            {
                "config": config_json(config),
                "scenario": json.dumps(scenario.to_dict(), sort_keys=True, separators=(",", ":")),
                "algo": str(algo),
                "seed": str(self.seed),
                "pfdrl_version": __version__,
                "torch_version": _torch_version(),
                "numpy_version": np.__version__,
                "command": str(command),
                "created_utc": datetime.fromtimestamp(start_ns // 1_000_000_000, timezone.utc).strftime(
                    "%Y-%m-%dT%H:%M:%SZ"
                ),
                "record": record,
                "segment": str(seg if seg is not None else 0),
                "log_format": S.LOG_FORMAT,
                "log_time_origin_ns": str(self._origin_ns),
            },
        )
        self.flush()

    # -- context manager: always finish the file --
    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
            return
        with contextlib.suppress(Exception):  # never mask the error that is already propagating
            self.close()

    def close(self) -> None:
        """Write the summary section and footer. After a write error the file is only closed:
        it then ends at its last successful flush plus whatever part of a record reached the disk,
        which the reader treats as a cut (everything flushed before stays readable)."""
        if self._closed:
            return
        self._closed = True
        if self._failed:
            with contextlib.suppress(OSError):
                self._file.close()
            return
        try:
            with self._io():
                self._w.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
        finally:
            with contextlib.suppress(OSError):
                self._file.close()

    def flush(self) -> None:
        """Finish the open chunk and push the file to the OS (and disk, with fsync)."""
        with self._io():
            self._w.flush()
            if self._fsync:
                os.fsync(self._file.fileno())

    @contextlib.contextmanager
    def _io(self) -> Iterator[None]:
        """Turn a write error (disk full, I/O error) into one clear RunFailure; later writes refuse."""
        if self._failed:
            raise RunFailure(f"cannot write {self.path}: logging stopped after an earlier write error")
        try:
            yield
        except OSError as e:
            self._failed = True
            why = e.strerror or str(e)
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                why += " (disk full)"
            raise RunFailure(
                f"cannot write {self.path}: {why}; logging stopped, the log stays readable up to its last "
                f"flush ({self._flushed_episodes} episode(s))"
            ) from None

    # -- helpers --
    def _now_ns(self) -> int:
        return 0 if self._zero_wall else time.time_ns()

    def _add(self, channel: int, log_time: int, data: bytes, publish_time: int) -> None:
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        with self._io():
            self._w.add_message(channel, log_time, data, publish_time, seq)
        self._last_log_time = max(self._last_log_time, log_time)

    def _log_time_origin(self, start_ns: int, seg: int | None) -> int:
        """The run's wall-clock origin: this segment's start in whole seconds, or for a later
        segment (a resumed run) the first segment's, so the run keeps one timeline. A first segment
        written by pfdrl < 0.2 (log format 1) counted from 0, and so does the rest of that run."""
        first = self.path.parent / "run.mcap"
        if not seg or not first.is_file():
            return start_ns - start_ns % 1_000_000_000
        from pfdrl_cli.record.reader import read_run_metadata  # the reader imports this module

        return int(read_run_metadata(first).get("log_time_origin_ns", "0"))

    def sim_time_ns(self, episode: int, t: int) -> int:
        """Simulated ns since the run started: (k * episode_slots + t) * slot_s * 1e9."""
        return (int(episode) * self.scenario.episode_slots + int(t)) * self._slot_ns

    def slot_log_time(self, episode: int, t: int) -> int:
        """The log time of episode k's slot t: the run's origin + its simulated time."""
        return self._origin_ns + self.sim_time_ns(episode, t)

    def episode_log_time(self, episode: int) -> int:
        """An episode's messages sit at its end: the log time of its last slot."""
        return self.slot_log_time(episode, self.scenario.episode_slots - 1)

    def records_steps(self, episode: int) -> bool:
        """Whether episode `episode`'s slots go to /pfdrl/step (every:K: episodes 0, K, 2K, ...; for
        greedy evaluations during training, give the world: worlds 0, K, 2K, ... at every evaluation)."""
        return self._every is not None and int(episode) % self._every == 0

    def _time_of(self, buf: EpisodeBuffer, e: int, t: int) -> int:
        """The log time of slot t of the buffer's episode e: its own simulated time, or for a greedy
        evaluation after K training episodes, which takes none of the run's, the start of episode K."""
        if buf.trained_episodes is not None:
            return self.slot_log_time(buf.trained_episodes, 0)
        return self.slot_log_time(int(buf.episodes[e]), t)

    # -- API --
    def write_episodes(self, buf: EpisodeBuffer, wall_s: float) -> list[dict[str, Any]]:
        """Write the buffer's E episodes in episode order (steps per record mode, then the episode
        message of each), flush, and return the per-episode summaries as written."""
        if self._closed:
            raise RuntimeError("RunWriter is closed")
        sc, T = self.scenario, buf.t
        if T == 0:
            raise ValueError("write_episodes: the buffer holds no slots")
        wall = 0.0 if self._zero_wall else float(wall_s)
        publish = self._now_ns()  # one wall-clock stamp per batch: these messages are published together
        order = np.argsort(buf.episodes, kind="stable")
        evaluating = buf.trained_episodes is not None
        rec = [e for e in order.tolist() if self.records_steps(int((buf.worlds if evaluating else buf.episodes)[e]))]
        step_msgs: dict[int, list[bytes]] = {}
        if rec:
            sel = np.asarray(rec)
            q = S.quantise_step(
                *(
                    np.swapaxes(a[:T][:, sel], 0, 1)
                    for a in (
                        buf.uav_xy,
                        buf.user_xy,
                        buf.action,
                        buf.reward,
                        buf.rate_bps,
                        buf.served,
                        buf.energy_flight_j,
                        buf.energy_compute_j,
                        buf.violations,
                    )
                )
            )
            flat = {k: v.reshape((len(rec) * T,) + v.shape[2:]) for k, v in q.items()}
            msgs = encode_steps(np.repeat(buf.episodes[sel], T), np.tile(np.arange(T), len(rec)), flat)
            for i, e in enumerate(rec):
                step_msgs[e] = msgs[i * T : (i + 1) * T]
        Episode = self._classes["Episode"]
        summaries = []
        for e in order.tolist():
            k = int(buf.episodes[e])
            if e in step_msgs:
                for t, m in enumerate(step_msgs[e]):
                    lt = self._time_of(buf, e, t)
                    self._add(self._ch_step, lt, m, publish)
                    if self.foxglove and not evaluating:  # an evaluation's slots share one instant: no scene
                        self._add(
                            self._ch_scene,
                            lt,
                            fox.scene_message(
                                sc,
                                lt,
                                lt - self._origin_ns,
                                S.dequantise_xy(S.quantise_xy(buf.uav_xy[t, e])),
                                S.dequantise_xy(S.quantise_xy(buf.user_xy[t, e])),
                                buf.served[t, e],
                                k,
                                t,
                            ),
                            publish,
                        )
                self.counts[S.STEP_TOPIC] += T
                if self.foxglove and not evaluating:
                    self.counts[S.SCENE_TOPIC] += T
            summ = S.episode_summary(
                buf.reward[:T, e],
                buf.rate_bps[:T, e],
                buf.energy_flight_j[:T, e],
                buf.energy_compute_j[:T, e],
                buf.violations[:T, e],
                sc,
            )
            msg = Episode(
                episode=k,
                phase=buf.phase,
                env_seed=int(buf.env_seeds[e]),
                initial_uav_xy=S.quantise_xy(buf.initial_uav_xy[e]).ravel().tolist(),
                initial_user_xy=S.quantise_xy(buf.initial_user_xy[e]).ravel().tolist(),
                avg_rate_bps=summ["avg_rate_bps"],
                energy_j=summ["energy_j"].tolist(),
                violations=summ["violations"].tolist(),
                wall_s=wall,
                slots=T,
                steps_recorded=e in step_msgs,
                trained_episodes=buf.trained_episodes or 0,
                world=int(buf.worlds[e]),
                local_return=summ["local_return"].tolist(),
                **{"return": summ["return"].tolist()},
            )
            when = self._time_of(buf, e, 0) if evaluating else self.episode_log_time(k)
            self._add(self._ch_episode, when, msg.SerializeToString(), publish)
            self.counts[S.EPISODE_TOPIC] += 1
            summaries.append(
                {
                    **S.summary_row(k, buf.phase, int(buf.env_seeds[e]), summ, wall, T, e in step_msgs),
                    **({"trained_episodes": buf.trained_episodes, "world": int(buf.worlds[e])} if evaluating else {}),
                }
            )
        self.flush()
        self._flushed_episodes += len(summaries)
        return summaries

    def write_train(self, episode: int, metrics: Mapping[str, float | Sequence[float]]) -> None:
        """Training metrics after `episode`, name -> a number or a sequence of one per agent, logged
        as they are (whatever the learner reports; written to the open chunk, on disk at the next flush)."""
        msg = self._classes["Train"](episode=int(episode))
        for name, value in metrics.items():
            per_agent = not isinstance(value, (int, float))
            msg.metrics.add(name=str(name), values=[float(x) for x in np.ravel(value)], per_agent=per_agent)
        self._add(self._ch_train, self.episode_log_time(episode), msg.SerializeToString(), self._now_ns())
        self.counts[S.TRAIN_TOPIC] += 1

    def write_checkpoint(self, name: str, tensors: Mapping[str, Any], meta: Mapping[str, str]) -> str:
        """Attach `checkpoint/<name>.safetensors` (safetensors only, never pickle); returns its name."""
        from safetensors.numpy import save

        if not _CHECKPOINT_NAME.match(name) or ".." in name:
            raise ValueError(f"checkpoint name {name!r}: use letters, digits, '.', '_' and '-' only")
        arrays: dict[str, np.ndarray] = {}
        for key, v in tensors.items():
            if hasattr(v, "detach"):  # a torch.Tensor, converted without importing torch here
                v = v.detach().cpu().numpy()
            arrays[str(key)] = np.ascontiguousarray(np.asarray(v))
        bad = [k for k, v in meta.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise TypeError(f"checkpoint meta must map str to str (bad key {bad[0]!r})")
        data = canonical_safetensors(save(arrays, metadata=dict(meta)))
        full = f"{S.CHECKPOINT_PREFIX}{name}{S.CHECKPOINT_SUFFIX}"
        with self._io():
            self._w.flush()  # messages before the attachment stay before it in the file
            self._w.add_attachment(
                create_time=self._now_ns(),
                log_time=self._last_log_time,
                name=full,
                media_type=S.SAFETENSORS_MEDIA_TYPE,
                data=data,
            )
        self.flush()
        self.checkpoints.append(full)
        return full
