"""Fuzzing the log reader and the commands that read logs with mutated and truncated MCAP files,
and the readers of resume files, results files and a log's pfdrl.run metadata with hostile data.

A real 2-episode smoke training log (steps, episodes, train metrics, a checkpoint) is mutated with
byte flips, insertions and deletions and optionally cut short. The library may only raise
`PfdrlError` subclasses; `pfdrl info`, `replay --verify` and `evaluate` may only exit 0, 1 or 2,
with exactly one `pfdrl: error:` line on failure. Every example runs under a wall-clock alarm, so a
hang fails the test instead of stalling it. Resume files are mutated byte by byte and rewritten
with hostile metadata or tensors under a valid checksum; results files and pfdrl.run metadata get
values of any JSON type (NaN, huge integers, lists where objects belong).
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
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument
from test_hostile import relog, rewrite_resume  # tests/ is on sys.path (no package)

from pfdrl_cli.cli import main
from pfdrl_cli.errors import PfdrlError
from pfdrl_cli.record import open_log
from pfdrl_cli.record.verify import verify_log

EXAMPLE_LIMIT_S = 20


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["train", "--scenario", "smoke", "--preset", "smoke", "--episodes", "2", "--eval-every", "0",
                     "--out", str(d / "run"), "--json"])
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


# ---------------------------------------------------------------------------------------------
# resume files, results files and a log's pfdrl.run metadata: hostile data of the other kinds

_json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True),
                       st.text(max_size=12))
_json = st.recursive(_json_leaf, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                         st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                     max_leaves=8)


@pytest.fixture(scope="module")
def resume_dir(work) -> Path:
    """A copy of the trained run whose resume file the examples replace."""
    import shutil

    d = work / "resume-fuzz"
    shutil.copytree(work / "run", d, ignore=shutil.ignore_patterns(".lock"))
    return d


_resume_edit = st.one_of(
    st.tuples(st.just("bytes"), mutations),
    st.tuples(st.just("meta"), st.tuples(st.sampled_from(["episodes_done", "episodes_spawned", "env_steps",
                                                          "checkpoint", "noise_rng", "checksum"]),
                                         st.one_of(st.none(), st.text(max_size=20), _json.map(json.dumps)))),
    st.tuples(st.just("tensor"), st.tuples(st.sampled_from(["actor.eval.w0", "critic.eval.b1", "alpha", "rng.keys",
                                                            "counter.updates", "buffer.size", "buffer.state",
                                                            "meta.config", "adam.actor.exp_avg"]),
                                           st.sampled_from(["<f4", "<f8", "<i8", "u1"]),
                                           st.lists(st.integers(0, 3), max_size=4),
                                           st.sampled_from([0.0, 1.0, float("nan"), 1e300, -7.0]))),
)


@settings(max_examples=80, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(edit=_resume_edit)
# a float where a count belongs: int() of inf / NaN raised OverflowError / ValueError past the checks
@example(edit=("tensor", ("buffer.size", "<f4", [], 1e300)))
@example(edit=("tensor", ("buffer.size", "<f4", [], float("nan"))))
@example(edit=("tensor", ("counter.updates", "<f4", [], 1e300)))
def test_resume_raises_only_pfdrl_errors_on_hostile_resume_files(work, resume_dir, edit):
    """Mutated bytes (caught by the checksum or the layout), and metadata or tensors replaced with
    the checksum recomputed (what a crafted file holds): one-line PfdrlError or an exact load."""
    import numpy as np

    from pfdrl_cli.learn import LearnerConfig, StackedMaddpg
    from pfdrl_cli.sim import UavMecEnv
    from pfdrl_cli.training import _resume, _Run

    path = resume_dir / "resume.safetensors"
    original = (work / "run" / "resume.safetensors").read_bytes()
    kind, spec = edit
    if kind == "bytes":
        path.write_bytes(mutate(original, spec))
    else:
        path.write_bytes(original)
        if kind == "meta":
            rewrite_resume(path, {spec[0]: spec[1]})
        else:
            key, dtype, shape, fill = spec
            rewrite_resume(path, tensors={key: np.full(shape, fill).astype(dtype)})
    log = open_log(work / "run")
    sc = log.scenario
    env = UavMecEnv(sc, num_envs=1, seed=0)
    learner = StackedMaddpg(LearnerConfig.from_dict(log.metadata["config"]["learner"]), env.obs_index, env.state_dim,
                            seeds=[0])
    with time_limit(EXAMPLE_LIMIT_S):
        try:
            _resume(learner, [_Run(0, 0, resume_dir)])
        except PfdrlError as e:
            _event(f"refused: {type(e).__name__}: {str(e).replace(str(path), '')[:50]}")
            assert str(e) and "\n" not in str(e)
        else:
            assert learner.check_finite() is None
            _event(f"loaded ({kind})")


@pytest.fixture(scope="module")
def results_file(work) -> dict:
    from pfdrl_cli.analysis.grid import Cell, write_results

    d = work / "results-base"
    d.mkdir(exist_ok=True)
    cell = Cell("smoke", "smoke", None, None, "pf-maddpg", None, 0, 2, "smoke")
    return json.loads(write_results(d, cell, open_log(work / "run").episodes(), 1.0, {}).read_text())


_results_edit = st.tuples(
    st.sampled_from(["return", "avg_rate_bps", "energy_j", "violations", "wall_s", "episode", "local_return",
                     "alpha", "version", "cell", "cell.seed", "cell.alpha", "cell.algo", "cell.episodes",
                     "cell.scenario_label", "cell.users", "cell.heterogeneity", "cell.preset"]),
    _json,
)


@settings(max_examples=60, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(edit=_results_edit)
def test_compare_from_exits_cleanly_on_hostile_results_files(work, results_file, edit):
    key, value = edit
    d = json.loads(json.dumps(results_file))
    if key.startswith("cell."):
        d["cell"][key[5:]] = value
    else:
        d[key] = value
    n = next(_counter)
    path = work / f"results-{n}" / "results.json"
    path.parent.mkdir()
    path.write_text(json.dumps(d))
    with time_limit(EXAMPLE_LIMIT_S):
        code, out, err = _cli(["compare", "--from", str(path), "--no-figures", "--out", str(work / f"report-{n}")])
    _event(f"compare --from exit {code}")
    assert code in (0, 1, 2), err
    assert "Traceback" not in err and "internal error" not in err, err
    if code:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("pfdrl: error: "), err


_metadata_edit = st.tuples(
    st.sampled_from(["config", "scenario", "seed", "algo", "record", "command", "pfdrl_version", "created_utc",
                     "log_format", "segment"]),
    st.one_of(st.text(max_size=30), _json.map(json.dumps)),
)


@settings(max_examples=40, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(edit=_metadata_edit)
def test_commands_exit_cleanly_on_logs_with_hostile_metadata(work, edit):
    """A log's pfdrl.run values replaced by any text or JSON: info, replay, evaluate and
    train --resume exit 0, 1 or 2 with one line."""
    import shutil

    n = next(_counter)
    d = work / f"meta-{n}"
    shutil.copytree(work / "run", d, ignore=shutil.ignore_patterns(".lock", "run.mcap"))
    relog(work / "run" / "run.mcap", d / "run.mcap", {edit[0]: edit[1]})
    for argv in (["info", str(d), "--json"], ["replay", str(d), "--verify"],
                 ["evaluate", str(d), "--episodes", "1", "--out", str(work / f"meta-ev{n}")],
                 ["train", "--resume", str(d), "--episodes", "2"]):
        with time_limit(EXAMPLE_LIMIT_S):
            code, out, err = _cli(argv)
        _event(f"{argv[0]} exit {code}")
        assert code in (0, 1, 2), (argv, code, err)
        assert "Traceback" not in err and "internal error" not in err, (argv, err)
        if code:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("pfdrl: error: "), (argv, err)
