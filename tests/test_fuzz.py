"""Fuzzing the log reader and the commands that read logs with mutated and truncated MCAP files.

A real 2-episode smoke training log (steps, episodes, train metrics, a checkpoint) is mutated with
byte flips, insertions and deletions and optionally cut short. The library may only raise
`PfdrlError` subclasses; `pfdrl info`, `replay --verify` and `evaluate` may only exit 0, 1 or 2,
with exactly one `pfdrl: error:` line on failure. Every example runs under a wall-clock alarm, so a
hang fails the test instead of stalling it.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument

from pfdrl_cli.cli import main
from pfdrl_cli.errors import PfdrlError
from pfdrl_cli.record import open_log
from pfdrl_cli.record.verify import verify_log

EXAMPLE_LIMIT_S = 20


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "2", "--out",
                     str(d / "run"), "--json"])
    assert code == 0
    return d


@pytest.fixture(scope="module")
def original(work) -> bytes:
    data = (work / "run" / "run.mcap").read_bytes()
    log = open_log(work / "run")
    assert log.recorded_episodes() == [0, 1] and log.checkpoint_names() == ["ep2"] and not log.truncated
    return data


class ExampleTimeout(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    def on_alarm(signum: int, frame: object) -> None:
        raise ExampleTimeout(f"an example took more than {seconds} s (a hang?)")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# a position anywhere in the file, or near its start (magic, header, schemas, channels, metadata)
_anywhere = st.integers(0, 2**32 - 1).map(lambda v: (v * 2654435761 % 2**32) / 2**32)  # small v spread out too
_pos = st.one_of(_anywhere, _anywhere, _anywhere, st.integers(0, 4095))
_mutation = st.tuples(st.sampled_from(["flip", "insert", "delete"]), _pos, st.binary(min_size=1, max_size=16))
mutations = st.tuples(st.lists(_mutation, min_size=0, max_size=4),
                      st.one_of(st.none(), _anywhere))


def mutate(data: bytes, spec: tuple[list[tuple[str, float | int, bytes]], float | None]) -> bytes:
    edits, cut = spec
    b = bytearray(data)
    for op, pos, blob in edits:
        if not b:
            break
        i = int(pos * len(b)) if isinstance(pos, float) else min(pos, len(b) - 1)
        if op == "flip":
            for j, x in enumerate(blob[:4]):
                if i + j < len(b):
                    b[i + j] ^= x or 0xFF
        elif op == "insert":
            b[i:i] = blob
        else:
            del b[i : i + len(blob)]
    if cut is not None:
        b = b[: int(cut * len(b))]
    return bytes(b)


def _event(what: str) -> None:
    with contextlib.suppress(InvalidArgument):  # outside @given (a plain test) there are no statistics
        event(what)


def _exercise(path: Path) -> None:
    """Everything a command may ask of a log."""
    log = open_log(path)
    _event(f"opened: {len(log.episodes())} episodes, {len(log.checkpoint_names())} checkpoints")
    log.episodes()
    log.train_metrics()
    for k in log.recorded_episodes():
        log.steps(k)
        log.steps(k, raw=True)
    for name in log.checkpoint_names():
        log.load_checkpoint(name)
    verify_log(log)


@settings(max_examples=300, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(spec=mutations)
def test_reader_raises_only_pfdrl_errors_on_mutated_logs(work, original, spec):
    path = work / "lib.mcap"
    path.write_bytes(mutate(original, spec))
    with time_limit(EXAMPLE_LIMIT_S):
        try:
            _exercise(path)
        except PfdrlError as e:
            _event(f"refused: {type(e).__name__}: {str(e).replace(str(path), '')[:60]}")
            assert str(e) and "\n" not in str(e)


def test_unmutated_copy_reads_back_whole(work, original):
    path = work / "same.mcap"
    path.write_bytes(mutate(original, ([], None)))
    _exercise(path)
    assert not open_log(path).truncated


def test_flipped_checkpoint_byte_is_refused_not_loaded(work, original):
    """Attachments carry a CRC that mcap's reader skips; pfdrl checks it, so a corrupt checkpoint
    is never loaded as slightly different weights."""
    i = original.index(b"critic.eval")  # inside the safetensors header of checkpoint/ep2
    for where in (i, len(original) // 2):
        b = bytearray(original)
        b[where] ^= 0x01
        path = work / "flip.mcap"
        path.write_bytes(bytes(b))
        log = open_log(path)
        assert log.truncated and "CRC" in " ".join(log.problems)
        assert "ep2" not in log.checkpoint_names()
        assert [e["episode"] for e in log.episodes()] == [0, 1]  # the episodes before it are intact


_counter = itertools.count()


def _cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@settings(max_examples=60, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(spec=mutations)
def test_commands_exit_cleanly_on_mutated_logs(work, original, spec):
    path = work / "cli.mcap"
    path.write_bytes(mutate(original, spec))
    n = next(_counter)
    for argv in (["info", str(path), "--json"], ["replay", str(path), "--verify"],
                 ["evaluate", str(path), "--episodes", "1", "--out", str(work / f"ev{n}")]):
        with time_limit(EXAMPLE_LIMIT_S):
            code, out, err = _cli(argv)
        _event(f"{argv[0]} exit {code}")
        assert code in (0, 1, 2), (argv, code, err)
        assert "Traceback" not in err and "internal error" not in err, (argv, err)
        if code:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("pfdrl: error: "), (argv, err)
        elif argv[0] == "info":
            assert isinstance(json.loads(out)["truncated"], bool)
