"""Reading pfdrl logs: one .mcap segment or a run directory (all segments, in order).

Files are read with a forward scan (mcap's StreamReader), never through the summary section at
the end, so a file cut short by a crash still yields every record that was complete before the
cut; `RunLog.truncated` then says so. Messages are decoded with mcap-protobuf-support's decoder
from the schemas the file itself carries. Checkpoints are loaded with safetensors only; nothing
here ever unpickles.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from pfdrl_cli.errors import DataError, PfdrlError, UsageError
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.writer import segment_paths
from pfdrl_cli.sim.scenario import Scenario, scenario_from_dict

MAGIC = b"\x89MCAP0\r\n"
REQUIRED_METADATA = (
    "config",
    "scenario",
    "algo",
    "seed",
    "pfdrl_version",
    "torch_version",
    "numpy_version",
    "command",
    "created_utc",
)


# What reading one log may cost, where the cost arises (a log is untrusted data; a crafted file of
# a few KB can claim gigabytes, or hold millions of records that inflate from nothing). Chunks are
# inflated as a stream, record by record, so memory holds one chunk's parsed records, not its
# inflated bytes; a message on a topic the reader does not keep is skipped, not read. Per log of
# S bytes (all its segments):
#   - a chunk claims at most _CHUNK_MAX_BYTES inflated (pfdrl writes 4 MiB chunks);
#   - all chunks inflate to at most 16 MiB + 4096 S bytes (the time zstd spends): pfdrl's own
#     chunks inflate 1.5-17x, and 470x for a foxglove log of a world whose users stand still;
#   - at most 16,384 + S records (each costs Python time and an object): pfdrl's logs hold up to
#     0.07 records per compressed byte;
#   - the records read keep at most 16 MiB + 512 S bytes in memory (message data plus 64 B each):
#     pfdrl's logs keep up to ~20 bytes per compressed byte.
# A log that crosses a bound reads as corrupt from that record on; what came before is kept.
_CHUNK_MAX_BYTES = 256 * 2**20
_ALLOWANCE_BYTES = 16 * 2**20
_INFLATE_PER_BYTE = 4096
_RECORDS_ALLOWANCE = 16_384
_KEPT_PER_BYTE = 512
_RECORD_OVERHEAD = 64  # bytes charged per record kept, for its Python object
_BLOCK = 1 << 20  # inflated bytes read at a time


class _Budget:
    """The bounds above for a log of `size` bytes, charged as records are read."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.inflate = _ALLOWANCE_BYTES + _INFLATE_PER_BYTE * size
        self.records = _RECORDS_ALLOWANCE + size
        self.kept = _ALLOWANCE_BYTES + _KEPT_PER_BYTE * size

    def _over(self, what: str) -> _CorruptRecord:
        return _CorruptRecord(f"past pfdrl's bound for a log of {self.size} bytes: it would {what} "
                              "(a decompression bomb?)")

    def inflated(self, n: int) -> None:
        self.inflate -= n
        if self.inflate < 0:
            raise self._over(f"inflate to more than {_ALLOWANCE_BYTES + _INFLATE_PER_BYTE * self.size} bytes")

    def record(self) -> None:
        self.records -= 1
        if self.records < 0:
            raise self._over(f"hold more than {_RECORDS_ALLOWANCE + self.size} records")

    def keep(self, n: int) -> None:
        self.kept -= n + _RECORD_OVERHEAD
        if self.kept < 0:
            raise self._over(f"keep more than {_ALLOWANCE_BYTES + _KEPT_PER_BYTE * self.size} bytes of records")


class _StrictStream:
    """A file wrapper whose short read means end of data: a record cut by a crash is never
    half-parsed (mcap's reader only notices a read that returns nothing at all). It also keeps
    the raw bytes read since `mark()`, so a top-level record's own CRC can be checked."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self._reads: list[bytes] = []

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EndOfFile()
        self._reads.append(data)
        return data

    def mark(self) -> None:
        self._reads = []

    def since_mark(self) -> bytes:
        return b"".join(self._reads)


class _CorruptRecord(McapError):
    pass


def _check_attachment_crc(rec: Attachment, raw: bytes) -> None:
    """MCAP attachments carry a CRC32 of their fields that mcap's reader skips; check it, so a
    flipped bit inside a checkpoint is refused rather than loaded as slightly different weights."""
    name, media = rec.name.encode("utf-8"), rec.media_type.encode("utf-8")
    n = 8 + 8 + 4 + len(name) + 4 + len(media) + 8 + len(rec.data)
    body = raw[9:]  # after opcode (1) and record length (8)
    if len(body) < n + 4:
        raise _CorruptRecord(f"attachment {rec.name!r} is cut short")
    (stored,) = struct.unpack("<I", body[n : n + 4])
    if stored != 0 and stored != zlib.crc32(body[:n]):
        raise _CorruptRecord(f"attachment {rec.name!r} fails its CRC check")


def _iter_records(f: IO[bytes], size: int, *, expand_chunks: bool = True, keep: set[str] | None = None,
                  budget: _Budget | None = None) -> Any:
    """Every record of an MCAP file in file order, chunks expanded (inflated as a stream within
    `budget`, CRCs checked), attachment CRCs checked. Messages on a topic outside `keep` (None:
    keep all) come with empty data, which is skipped unread. Raises EndOfFile at a cut and
    McapError (or a zstd / zlib / unicode error) at corrupt data; records before either have
    already been yielded."""
    budget = budget or _Budget(size)
    stream = _StrictStream(f)
    reader = StreamReader(
        stream,  # type: ignore[arg-type]
        emit_chunks=True,
        validate_crcs=True,
        record_size_limit=max(size, 1),
    )
    topics: dict[int, str] = {}
    for rec in reader.records:
        budget.record()
        if isinstance(rec, Attachment):
            _check_attachment_crc(rec, stream.since_mark())
        stream.mark()
        if isinstance(rec, Chunk):
            if expand_chunks:
                yield from _chunk_records(rec, topics, keep, budget)
            continue
        if isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        elif isinstance(rec, Message):
            budget.keep(len(rec.data))
        yield rec


class _Inflated:
    """A chunk's records section as a stream: at most the bytes the chunk claims, read in blocks."""

    def __init__(self, chunk: Chunk, budget: _Budget) -> None:
        if chunk.compression not in ("", "zstd"):
            raise _CorruptRecord(f"chunk compression {chunk.compression!r} is not one pfdrl writes")
        if chunk.uncompressed_size > _CHUNK_MAX_BYTES:
            raise _CorruptRecord(f"chunk claims {chunk.uncompressed_size} bytes inflated (limit {_CHUNK_MAX_BYTES})")
        if chunk.compression == "zstd":
            import zstandard

            self._src: Any = zstandard.ZstdDecompressor().stream_reader(chunk.data)
        else:
            self._src = io.BytesIO(chunk.data)
        self.left = self._unpulled = chunk.uncompressed_size  # bytes not yet read / not yet inflated
        self.crc, self._budget = 0, budget  # of the bytes inflated: all of them once `left` is 0
        self._buf, self._pos = b"", 0

    def read(self, n: int) -> bytes:
        p, end = self._pos, self._pos + n
        if end <= len(self._buf) and n <= self.left:  # the common case: inside the block at hand
            self._pos, self.left = end, self.left - n
            return self._buf[p:end]
        if n > self.left:
            raise _CorruptRecord("a record runs past the end of its chunk")
        self.left -= n
        out = []
        while n:
            if self._pos == len(self._buf):
                self._buf, self._pos = self._src.read(min(_BLOCK, self._unpulled)), 0
                if not self._buf:
                    raise _CorruptRecord("chunk inflates to fewer bytes than it claims")
                self._unpulled -= len(self._buf)
                self._budget.inflated(len(self._buf))
                self.crc = zlib.crc32(self._buf, self.crc)
            piece = self._buf[self._pos : self._pos + n]
            self._pos += len(piece)
            out.append(piece)
            n -= len(piece)
        return out[0] if len(out) == 1 else b"".join(out)

    def skip(self, n: int) -> None:
        while n:
            n -= len(self.read(min(n, _BLOCK)))


_META_RECORD_MAX = 16 * 2**20  # a schema or channel record (pfdrl's are a few KB)


def _chunk_records(chunk: Chunk, topics: dict[int, str], keep: set[str] | None, budget: _Budget) -> list[Any]:
    """The schema, channel and message records of a chunk, all of them or none: a chunk whose
    CRC fails yields nothing (as mcap's breakup_chunk), so they are gathered first."""
    src = _Inflated(chunk, budget)
    out: list[Any] = []
    try:
        while src.left:
            head = src.read(9)
            opcode, length = head[0], int.from_bytes(head[1:], "little")
            budget.record()
            if opcode == Opcode.MESSAGE:
                if length < 22:
                    raise _CorruptRecord("a message record is shorter than its fixed fields")
                channel_id, sequence, log_time, publish_time = struct.unpack("<HIQQ", src.read(22))
                kept = keep is None or topics.get(channel_id) in keep
                if kept:
                    budget.keep(length - 22)
                    data = src.read(length - 22)
                else:
                    src.skip(length - 22)
                    data = b""
                out.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                                   publish_time=publish_time, data=data))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                if length > _META_RECORD_MAX:
                    raise _CorruptRecord(f"a schema or channel record of {length} bytes")
                budget.keep(length)
                body = ReadDataStream(io.BytesIO(src.read(length)))
                rec = Schema.read(body) if opcode == Opcode.SCHEMA else Channel.read(body)
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                out.append(rec)
            else:  # an opcode a chunk does not hold in pfdrl's logs: skipped, as mcap's reader does
                src.skip(length)
    except (EndOfFile, struct.error, UnicodeDecodeError) as e:
        raise _CorruptRecord(f"a record in a chunk does not parse ({type(e).__name__})") from None
    if chunk.uncompressed_crc and src.crc != chunk.uncompressed_crc:
        raise _CorruptRecord("chunk fails its CRC check")
    return out


@dataclass
class _AttachmentRef:
    name: str
    segment: Path
    log_time: int
    media_type: str
    size: int
    ordinal: int = 0  # which attachment record of the segment (0-based): re-reading picks this copy


@dataclass
class _Segment:
    path: Path
    metadata: dict[str, str] | None = None
    truncated: bool = False
    problem: str = ""
    footer: bool = False


@dataclass
class RunLog:
    """What a log holds. Build with `open_log(path)`."""

    path: Path
    segments: list[Path]
    metadata: dict[str, Any]  # the first segment's pfdrl.run (the run as it was started)
    segment_metadata: list[dict[str, Any]]  # each segment's pfdrl.run, in order (a resume's own flags)
    scenario: Scenario
    truncated: bool
    topic_counts: dict[str, int]
    problems: list[str] = field(default_factory=list)
    _episodes: dict[int, dict[str, Any]] = field(default_factory=dict, repr=False)
    _steps: dict[int, list[bytes]] = field(default_factory=dict, repr=False)
    _train: list[dict[str, Any]] = field(default_factory=list, repr=False)
    _attachments: dict[str, _AttachmentRef] = field(default_factory=dict, repr=False)

    # -- episodes --
    def episodes(self) -> list[dict[str, Any]]:
        """The run's own complete episodes (those whose /pfdrl/episode message is in the log: a
        training run's training episodes, an evaluation's episodes), in episode order. The greedy
        evaluations during training are `evaluations()`."""
        return [self._episodes[k] for k in sorted(self._episodes) if not S.is_training_eval(k)]

    def evaluations(self) -> list[dict[str, Any]]:
        """The greedy evaluations during training (`train --eval-every`), complete ones, ordered by
        `trained_episodes` then `world`; each is an episode of its own (`episode(k)`, `steps(k)`)."""
        return [self._episodes[k] for k in sorted(self._episodes) if S.is_training_eval(k)]

    def episode(self, k: int) -> dict[str, Any]:
        """One episode by its number, a run's own or a greedy evaluation's."""
        if k not in self._episodes:
            have = [e["episode"] for e in self.episodes()]
            hint = f" (episodes {have[0]}..{have[-1]})" if have else " (the log holds no complete episode)"
            raise UsageError(f"{self.path}: no episode {k}{hint}")
        return self._episodes[k]

    def _recorded(self) -> list[int]:
        return [
            k
            for k in sorted(self._episodes)
            if self._episodes[k]["steps_recorded"]
            and len(self._steps.get(k, ())) == self._episodes[k]["slots"]
        ]

    def recorded_episodes(self) -> list[int]:
        """The run's own episodes whose every slot is in /pfdrl/step."""
        return [k for k in self._recorded() if not S.is_training_eval(k)]

    def recorded_evaluations(self) -> list[int]:
        """The greedy evaluations during training whose every slot is in /pfdrl/step."""
        return [k for k in self._recorded() if S.is_training_eval(k)]

    def steps(self, episode: int, *, raw: bool = False) -> dict[str, np.ndarray]:
        """The slots of one episode as arrays with leading T.

        Positions are metres (float64) unless `raw`, which returns exactly the logged values
        (uint32 fixed-point positions) for bit-exact comparison; the other fields are as logged.
        """
        msgs = self._steps.get(int(episode))
        if not msgs:
            raise UsageError(
                f"{self.path}: episode {episode} has no recorded slots (recorded: "
                f"{_ranges(self.recorded_episodes()) or 'none'})"
            )
        return decode_steps(msgs, self.scenario, raw=raw)

    @property
    def log_time_origin_ns(self) -> int:
        """Wall-clock ns of simulated time 0: a message's `log_time - log_time_origin_ns` is its
        slot's simulated time (0 for logs written by pfdrl < 0.2, whose log times count from 0)."""
        return int(self.metadata.get("log_time_origin_ns", 0))

    def train_metrics(self) -> list[dict[str, Any]]:
        """The /pfdrl/train rows in episode order: {"episode": K, name: a number or [one per agent], ...}
        with every metric the learner logged (log format 1: critic_loss, actor_loss, noise_std,
        alpha, comm_bytes)."""
        return sorted(self._train, key=lambda r: r["episode"])

    # -- checkpoints --
    def checkpoint_names(self) -> list[str]:
        """Checkpoint names (`ep120` for attachment `checkpoint/ep120.safetensors`) in log order."""
        return [n[len(S.CHECKPOINT_PREFIX) : -len(S.CHECKPOINT_SUFFIX)] for n in self._attachments]

    def load_checkpoint(self, name: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """(tensors, meta) of a checkpoint, parsed by safetensors only."""
        full = (
            name
            if name.startswith(S.CHECKPOINT_PREFIX)
            else f"{S.CHECKPOINT_PREFIX}{name}{S.CHECKPOINT_SUFFIX}"
        )
        ref = self._attachments.get(full)
        if ref is None:
            raise UsageError(
                f"{self.path}: no checkpoint {name!r} (have: {', '.join(self.checkpoint_names()) or 'none'})"
            )
        data = _read_attachment(ref)
        what = f"{ref.segment}: checkpoint {name!r}"
        arrays, meta = parse_safetensors(data, what)
        for key, v in arrays.items():  # refused at load, never evaluated into a return
            if v.dtype.kind in "fc" and not np.isfinite(v).all():
                raise DataError(f"{what}: {key!r} holds non-finite values (NaN or inf); refused, as training stops "
                                "before it would checkpoint a diverged learner")
        return arrays, meta


def _ranges(xs: list[int]) -> str:
    """[0, 1, 2, 5] -> "0-2,5"."""
    out: list[str] = []
    i = 0
    while i < len(xs):
        j = i
        while j + 1 < len(xs) and xs[j + 1] == xs[j] + 1:
            j += 1
        out.append(str(xs[i]) if i == j else f"{xs[i]}-{xs[j]}")
        i = j + 1
    return ",".join(out)


# ---------------------------------------------------------------------------------------------


def parse_safetensors(data: bytes, what: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Validate and load safetensors bytes; anything else (e.g. a pickle) is a DataError.

    The header is checked by hand first (8-byte length, JSON, offsets inside the buffer) so the
    error names the problem; safetensors itself then parses the tensors. Nothing is executed.
    """
    refuse = f"{what} is not a valid safetensors file (refused: pfdrl loads checkpoints with safetensors only"
    if len(data) < 8:
        raise DataError(f"{refuse}; it is {len(data)} bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n == 0 or 8 + n > len(data):
        raise DataError(f"{refuse}; bad header length)")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise DataError(f"{refuse}; header is not JSON)") from None
    if not isinstance(header, dict):
        raise DataError(f"{refuse}; header is not a JSON object)")
    meta = header.get("__metadata__", {}) or {}
    if not isinstance(meta, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in meta.items()
    ):
        raise DataError(f"{refuse}; __metadata__ must map strings to strings)")
    from safetensors import SafetensorError
    from safetensors.numpy import load

    try:
        tensors = load(data)
    except (SafetensorError, ValueError, TypeError) as e:
        raise DataError(f"{refuse}; {e})") from None
    return dict(tensors), dict(meta)


def decode_steps(msgs: list[bytes], sc: Scenario, *, raw: bool = False) -> dict[str, np.ndarray]:
    Step = S.message_classes()["Step"]
    N, M, T = sc.num_uavs, sc.num_users, len(msgs)
    cols: dict[str, list[Any]] = {name: [] for name, _, _ in S.STEP_FIELDS}
    for b in msgs:
        m = Step.FromString(b)
        for name in cols:
            cols[name].append(getattr(m, name))
    shapes = {"N2": (N, 2), "M2": (M, 2), "N": (N,), "M": (M,)}
    dtypes = {
        "uav_xy": np.uint32,
        "user_xy": np.uint32,
        "action": np.float32,
        "reward": np.float32,
        "rate_bps": np.float32,
        "served": np.int32,
        "energy_flight_j": np.float32,
        "energy_compute_j": np.float32,
        "violations": np.uint32,
    }
    out: dict[str, np.ndarray] = {
        "episode": np.asarray(cols["episode"], dtype=np.int64),
        "t": np.asarray(cols["t"], dtype=np.int64),
    }
    for name, key in S.STEP_ARRAYS.items():
        try:
            arr = np.asarray([list(v) for v in cols[name]], dtype=dtypes[name]).reshape((T,) + shapes[key])
        except ValueError:
            raise DataError(
                f"/pfdrl/step field {name!r} does not match the scenario's N={N}, M={M}"
            ) from None
        out[name] = arr
    if not raw:
        out["uav_xy"] = S.dequantise_xy(out["uav_xy"])
        out["user_xy"] = S.dequantise_xy(out["user_xy"])
        out["served"] = out["served"].astype(np.int64)
        out["violations"] = out["violations"].astype(np.int64)
    return out


def _decode_pb(
    decoders: dict[int, Any],
    channel: Channel,
    schemas: dict[int, Schema],
    factory: DecoderFactory,
    data: bytes,
) -> Any:
    dec = decoders.get(channel.id)
    if dec is None:
        dec = factory.decoder_for(channel.message_encoding, schemas.get(channel.schema_id))
        if dec is None:
            raise DataError(f"channel {channel.topic}: no protobuf schema")
        decoders[channel.id] = dec
    return dec(data)


def _episode_dict(m: Any, sc: Scenario) -> dict[str, Any]:
    N, M = sc.num_uavs, sc.num_users
    return {
        "episode": int(m.episode),
        "phase": str(m.phase),
        "env_seed": int(m.env_seed),
        "initial_uav_xy": S.dequantise_xy(np.asarray(m.initial_uav_xy, dtype=np.uint32)).reshape(N, 2),
        "initial_user_xy": S.dequantise_xy(np.asarray(m.initial_user_xy, dtype=np.uint32)).reshape(M, 2),
        "return": list(getattr(m, "return")),
        "avg_rate_bps": float(m.avg_rate_bps),
        "energy_j": list(m.energy_j),
        "violations": [int(v) for v in m.violations],
        "local_return": list(getattr(m, "local_return", ())),  # logs before the field: none
        "wall_s": float(m.wall_s),
        "slots": int(m.slots),
        "steps_recorded": bool(m.steps_recorded),
        # a greedy evaluation during training: its point and world (fields logs before them lack)
        **({"trained_episodes": int(getattr(m, "trained_episodes", 0)), "world": int(getattr(m, "world", 0))}
           if S.is_training_eval(m.episode) else {}),
    }


def _check_metadata(md: dict[str, str], where: str) -> tuple[dict[str, Any], Scenario]:
    missing = [k for k in REQUIRED_METADATA if k not in md]
    if missing:
        raise DataError(f"{where}: pfdrl.run metadata lacks {', '.join(missing)}")
    out: dict[str, Any] = dict(md)
    fmt = md.get("log_format", "1")
    if fmt not in [str(v) for v in range(1, int(S.LOG_FORMAT) + 1)]:
        raise DataError(f"{where}: log format {fmt!r} was written by a newer pfdrl; this version reads log formats "
                        f"1 to {S.LOG_FORMAT} (upgrade pfdrl)")
    try:
        out["config"] = json.loads(md["config"])
        scen = json.loads(md["scenario"])
    except ValueError as e:
        raise DataError(f"{where}: pfdrl.run metadata holds invalid JSON ({e})") from None
    except RecursionError:
        raise DataError(f"{where}: pfdrl.run metadata holds invalid JSON (nested too deeply)") from None
    if not isinstance(out["config"], dict):
        raise DataError(f"{where}: pfdrl.run 'config' is not a JSON object")
    for table in ("learner", "train"):  # what train --resume and evaluate read (evaluate's own logs have neither)
        if table in out["config"] and not isinstance(out["config"][table], dict):
            raise DataError(f"{where}: pfdrl.run 'config' table {table!r} is not a JSON object")
    try:
        out["seed"] = int(md["seed"])
    except ValueError:
        raise DataError(f"{where}: pfdrl.run 'seed' is not an integer ({md['seed']!r})") from None
    try:  # absent in logs written by pfdrl < 0.2 (log format 1), whose log times count from 0
        out["log_time_origin_ns"] = int(md.get("log_time_origin_ns", "0"))
    except ValueError:
        raise DataError(f"{where}: pfdrl.run 'log_time_origin_ns' is not an integer "
                        f"({md['log_time_origin_ns']!r})") from None
    try:
        sc = scenario_from_dict(scen, source=f"{where} (pfdrl.run metadata)")
    except UsageError as e:  # a log is data: a bad scenario in it is unusable data, not a usage error
        raise DataError(str(e)) from None
    out["scenario"] = scen
    return out, sc


def _scan_segment(path: Path, seg: _Segment, log: dict[str, Any]) -> None:
    """Forward-scan one file, filling `log` with everything complete before any cut."""
    try:
        size = path.stat().st_size
        f = open(path, "rb")
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from None
    with f:
        head = f.read(len(MAGIC))
        if not head:
            raise DataError(f"{path}: empty file, not an MCAP log")
        if head != MAGIC:
            raise DataError(f"{path}: not an MCAP file (bad magic bytes)")
        f.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Any] = {}
        factory = DecoderFactory()
        sc: Scenario | None = log.get("scenario")
        counts: Counter[str] = log["counts"]
        # step messages wait here until their episode message arrives, so a later segment (after
        # --resume re-runs an episode) replaces an earlier partial copy cleanly
        pending: dict[int, list[bytes]] = {}
        try:
            n_attachments = 0
            for rec in _iter_records(f, size, keep={S.STEP_TOPIC, S.EPISODE_TOPIC, S.TRAIN_TOPIC},
                                     budget=log["budget"]):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata) and rec.name == S.METADATA_NAME:
                    seg.metadata = dict(rec.metadata)
                    parsed, seg_sc = _check_metadata(seg.metadata, str(path))
                    log["segment_metadata"].append(parsed)
                    if sc is None:
                        log["metadata"], sc = parsed, seg_sc
                        log["scenario"] = sc
                    elif seg_sc != sc:
                        # one run, one world: mixing scenarios would make replay and verify lie
                        raise DataError(f"{path}: its scenario differs from the run's first segment")
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise DataError(f"{path}: message on unknown channel {rec.channel_id}")
                    counts[ch.topic] += 1
                    if ch.topic not in (S.STEP_TOPIC, S.EPISODE_TOPIC, S.TRAIN_TOPIC):
                        continue
                    if sc is None:
                        raise DataError(f"{path}: pfdrl messages before the pfdrl.run metadata")
                    if ch.topic == S.STEP_TOPIC:
                        m = _decode_pb(decoders, ch, schemas, factory, rec.data)
                        pending.setdefault(int(m.episode), []).append(rec.data)
                    elif ch.topic == S.EPISODE_TOPIC:
                        ep = _episode_dict(_decode_pb(decoders, ch, schemas, factory, rec.data), sc)
                        k = ep["episode"]
                        log["episodes"][k] = ep
                        log["steps"].pop(k, None)
                        if k in pending:
                            log["steps"][k] = pending.pop(k)
                    else:
                        m = _decode_pb(decoders, ch, schemas, factory, rec.data)
                        log["train"][int(m.episode)] = _train_dict(m)
                elif isinstance(rec, Attachment):
                    n_attachments += 1
                    if rec.name.startswith(S.CHECKPOINT_PREFIX) and rec.name.endswith(S.CHECKPOINT_SUFFIX):
                        log["attachments"].pop(rec.name, None)  # a re-written name moves to the end
                        log["attachments"][rec.name] = _AttachmentRef(
                            rec.name, path, rec.log_time, rec.media_type, len(rec.data), n_attachments - 1
                        )
                elif isinstance(rec, Footer):
                    seg.footer = True
        except (EndOfFile, struct.error):
            seg.truncated = True
            seg.problem = "cut short (no footer): a crash or kill during writing"
        except (McapError, zlib.error, ValueError) as e:
            # a corrupt record (bad CRC, undecodable chunk or message): keep what came before it
            seg.truncated = True
            seg.problem = f"corrupt after the last good record ({type(e).__name__}: {e})"
        except PfdrlError:
            raise
        except Exception as e:  # the zstd library raises its own error types
            seg.truncated = True
            seg.problem = f"corrupt after the last good record ({type(e).__name__}: {e})"
        if pending:
            log["incomplete"].update(pending)
        if not seg.footer and not seg.truncated:
            seg.truncated = True
            seg.problem = "cut short (no footer)"


def _train_dict(m: Any) -> dict[str, Any]:
    """A /pfdrl/train message as a dict: its named metrics (log format 2), or the five fixed fields
    of log format 1 (pfdrl 0.1), told apart by the schema the file itself carries."""
    out: dict[str, Any] = {"episode": int(m.episode)}
    if "metrics" in m.DESCRIPTOR.fields_by_name:
        for x in m.metrics:
            out[str(x.name)] = [float(v) for v in x.values] if x.per_agent else float(x.values[0]) if x.values else 0.0
        return out
    out.update(critic_loss=list(m.critic_loss), actor_loss=list(m.actor_loss), noise_std=float(m.noise_std),
               alpha=list(m.alpha), comm_bytes=int(m.comm_bytes))
    return out


def _read_attachment(ref: _AttachmentRef) -> bytes:
    """Re-scan the segment for one attachment (attachments are not kept in memory): the same copy
    the first scan found (by its position among the attachments), CRC-checked again."""
    found = None
    why = "it is no longer in the file"
    try:
        with open(ref.segment, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            i = 0
            for rec in _iter_records(f, size, expand_chunks=False):
                if isinstance(rec, Attachment):
                    if i == ref.ordinal:
                        if rec.name == ref.name and len(rec.data) == ref.size:
                            found = rec.data
                        else:
                            why = "the file changed since it was opened"
                        break
                    i += 1
    except OSError as e:
        why = e.strerror or str(e)
    except Exception as e:  # a cut or corrupt record before it: the file changed under us
        why = f"{type(e).__name__}: {e}"
    if found is None:
        raise DataError(f"{ref.segment}: attachment {ref.name} could not be read back ({why})")
    return found


def read_run_metadata(path: str | Path) -> dict[str, str]:
    """The raw pfdrl.run metadata of one segment, read from the start of the file (it is written
    before any message); {} when the file holds none (e.g. cut before it)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            for rec in _iter_records(f, size):
                if isinstance(rec, Metadata) and rec.name == S.METADATA_NAME:
                    return dict(rec.metadata)
    except OSError as e:
        raise DataError(f"{p}: cannot read ({e.strerror or e})") from None
    except Exception:  # cut or corrupt before the metadata
        return {}
    return {}


def open_log(path: str | Path) -> RunLog:
    """Open one .mcap file or a run directory (all of its segments run.mcap, run.1.mcap, ...)."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: no such file or directory")
    if p.is_dir():
        segs = segment_paths(p)
        if not segs:
            raise UsageError(f"{p}: not a run directory (no run.mcap in it)")
    else:
        segs = [p]
    log: dict[str, Any] = {
        "counts": Counter(),
        "episodes": {},
        "steps": {},
        "train": {},
        "attachments": {},
        "incomplete": {},
        "metadata": None,
        "segment_metadata": [],
        "scenario": None,
        # one budget for all segments: a run directory of many small bombs gets one allowance
        "budget": _Budget(sum(s.stat().st_size for s in segs if s.is_file())),
    }
    seg_states = []
    for i, s in enumerate(segs):
        st = _Segment(s)
        try:
            _scan_segment(s, st, log)
        except DataError as e:
            # a later segment that a crash left empty (killed while creating it) must not hide the
            # earlier ones; an unusable first segment means the run cannot be read at all
            if i == 0 or "scenario differs" in str(e):
                raise
            st.truncated, st.problem = True, f"unreadable segment skipped ({e})"
        seg_states.append(st)
    if log["metadata"] is None:
        first = seg_states[0]
        if first.truncated and not first.footer and first.problem.startswith("corrupt"):
            raise DataError(f"{segs[0]}: unreadable before its pfdrl.run metadata ({first.problem})")
        raise DataError(f"{segs[0]}: an MCAP file but not a pfdrl log (no pfdrl.run metadata)")
    problems = [f"{st.path}: {st.problem}" for st in seg_states if st.problem]
    return RunLog(
        path=p,
        segments=segs,
        metadata=log["metadata"],
        segment_metadata=log["segment_metadata"],
        scenario=log["scenario"],
        truncated=any(st.truncated for st in seg_states),
        topic_counts=dict(log["counts"]),
        problems=problems,
        _episodes=log["episodes"],
        _steps=log["steps"],
        _train=list(log["train"].values()),
        _attachments=log["attachments"],
    )


__all__ = ["RunLog", "decode_steps", "open_log", "parse_safetensors", "read_run_metadata"]
