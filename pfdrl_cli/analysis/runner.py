"""Run the cells of a compare grid: a local process pool (default) or Ray tasks.

Work is split into tasks. Fresh cells that differ only in seed form one task trained as one
batched learner (`--batch-runs auto`: parameters [R * N, ...], R x E environments, one optimiser
step for all; each run keeps its own seeds, log and federated aggregation). Interrupted cells
(they have resume.safetensors) of one group that stopped at the same checkpoint resume as one
batched learner again (`training._resume` stacks their resume files); a finished cell
(results.json for the requested episodes) is skipped; a cell killed before its first checkpoint restarts from scratch.
Every task runs in a worker process and returns one status row per cell, so one failed run is
reported while the others go on.

SIGINT / SIGTERM (local backend): the main process forwards SIGTERM to its workers and cancels
the tasks not yet started; each task in flight finishes its episode, checkpoints every run and
returns status "interrupted" (no results.json), so re-running the same command resumes exactly.

Workers die with the main process: a kill -9 of it sends each worker SIGTERM (Linux's parent-death
signal; elsewhere a thread that watches the parent pid does the same within a second), and an
orphaned worker checkpoints its task, releases the runs' locks and exits. A re-run waits for them
(`CELL_LOCK_WAIT_S`) and resumes from those checkpoints.

Every cell's directory is written only under its RunLock; a cell that starts again is cleared of
the run files pfdrl wrote there (`rundir.clear_run`), never of anything else, and only when the
directory carries pfdrl's marker. A task reads its cells' state again under their locks when it
starts (the plan is only the driver's reading): a Ray task retried after its worker died resumes
what its first attempt checkpointed, and restarts only the cells that never reached a checkpoint.

Events `execute` yields, in the order they happen:

- `RunProgress(cell, episodes_done, episodes_total)`: one run's episodes so far, sent by the
  worker training it after every episode batch (local pool: a multiprocessing queue; one job: a
  thread's queue; Ray: a small actor). `cell` is the cell's directory relative to --out
  (`smoke/maddpg/s0`), its id in the grid. A retried Ray task starts again from its last
  checkpoint, so a run's `episodes_done` may go back.
- `Progress`: after every finished task, the status rows so far (one per cell: "done",
  "failed" with its error, or "interrupted").

Ray (`--backend ray`): `--address`, else RAY_ADDRESS, joins an existing cluster (no resource
arguments: the cluster has its own); with neither, pfdrl starts a private instance on 127.0.0.1.
Each task asks Ray for the CPUs its torch threads use (and one GPU on `cuda`) and sets its
threads from what Ray assigned it; it refuses to train when the worker's pfdrl is not the
driver's (version and a fingerprint of the package's files). A task whose worker dies is retried
(`RAY_TASK_RETRIES`) and resumes; a task that fails for good is one "failed" row per cell. Each
cell's results.json comes back in its status row through Ray's object store and the driver
writes it into --out when it is not there: a worker that cannot see the driver's --out (no
shared file system: it finds no `RAY_TOKEN_FILE` with this compare's token there) trains into
a directory of its own node (`node_dir` in the row), where its log and checkpoints stay.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from pfdrl_cli.analysis.grid import RESULTS_FILE, Cell, comm_per_episode, local_returns, write_results
from pfdrl_cli.learn.algos import algorithm

_STOP = {"flag": False}  # set by a signal: the task in flight stops at its next episode boundary
# a pool worker: its parent's pid, a task in flight; "emit": where RunProgress goes (any worker)
_WORKER: dict[str, Any] = {"parent": None, "busy": False, "emit": None}
# How long a cell waits for its lock: a worker orphaned by a kill -9 of the main process is
# finishing its episode batch and checkpointing (seconds; a batched paper-scale task, tens).
CELL_LOCK_WAIT_S = 120.0


def request_stop(signum: int | None = None, frame: Any = None) -> None:
    _STOP["flag"] = True


def _orphaned() -> bool:
    return _WORKER["parent"] is not None and os.getppid() != _WORKER["parent"]


def _worker_signal(signum: int, frame: Any) -> None:
    """SIGINT / SIGTERM in a worker: the task in flight checkpoints and stops; an idle orphan exits now."""
    request_stop()
    if _orphaned() and not _WORKER["busy"]:
        os._exit(1)


def _die_with_parent() -> None:
    """Ask Linux to send this process SIGTERM when its parent dies (prctl PR_SET_PDEATHSIG).

    The signal comes when the thread that started the worker ends; the pool starts its workers
    from the submitting thread, compare's main thread, which lives as long as the process.
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG


def _watch_parent() -> None:
    """The fallback where there is no parent-death signal: poll the parent pid, SIGTERM this process."""
    while not _orphaned():
        time.sleep(1.0)
    os.kill(os.getpid(), signal.SIGTERM)


def _worker_init(parent: int | None = None, events: Any = None) -> None:
    """Pool workers: SIGINT / SIGTERM ask the task in flight to checkpoint and stop; die with `parent`;
    the `pfdrl` command's malloc setting (pfdrl_cli/heap.py, inherited opt-out included); progress
    events into the `events` queue."""
    from pfdrl_cli.heap import apply_for_command

    apply_for_command()
    if events is not None:
        _WORKER["emit"] = events.put
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _worker_signal)
    if parent is None:
        return
    _WORKER["parent"] = parent
    _die_with_parent()
    if _orphaned():  # the parent died before the signal was asked for
        os._exit(1)
    threading.Thread(target=_watch_parent, name="pfdrl-parent-watch", daemon=True).start()


@dataclass(frozen=True)
class Task:
    cells: tuple[Cell, ...]
    out: str
    resume: bool
    threads: int
    command: str
    num_envs: int
    record: str
    checkpoint_every: int
    personalize: str | None = None
    learner: tuple[tuple[str, Any], ...] = ()  # LearnerConfig overrides (--learner KEY=VALUE), validated
    token: str = ""  # Ray: this compare's token in <out>/RAY_TOKEN_FILE (a worker that sees it shares --out)


def cell_state(cell: Cell, out: Path) -> str:
    """'done' | 'resume' | 'fresh' for a cell's run directory."""
    d = cell.run_dir(out)
    res = d / RESULTS_FILE
    if res.is_file():
        import json

        try:
            if json.loads(res.read_text())["cell"]["episodes"] == cell.episodes:
                return "done"
        except (OSError, ValueError, KeyError):
            pass
    if (d / "resume.safetensors").is_file():
        return "resume"
    return "fresh"


def plan_tasks(cells: list[Cell], out: Path, *, batch_runs: bool, jobs: int, command: str, num_envs: int,
               record: str, checkpoint_every: int, personalize: str | None,
               learner: tuple[tuple[str, Any], ...] = ()) -> tuple[list[Task], list[Cell]]:
    """Tasks to run and the cells that are already done."""
    from pfdrl_cli.training import RunLock

    done: list[Cell] = []
    resume: list[Cell] = []
    fresh: list[Cell] = []
    for c in cells:
        d = c.run_dir(out)
        # read under the cell's lock: a worker orphaned by a kill -9 of the last compare may still be
        # checkpointing there (it stops within an episode batch); what it leaves decides the plan
        with RunLock(d, wait_s=CELL_LOCK_WAIT_S) if d.is_dir() else contextlib.nullcontext():
            {"done": done, "resume": resume, "fresh": fresh}[cell_state(c, out)].append(c)
    threads = max(1, (os.cpu_count() or 1) // max(jobs, 1))
    from pfdrl_cli.rundir import check_clearable

    for c in fresh:  # refused before any training: a directory pfdrl would have to clear but did not create
        check_clearable(c.run_dir(out))
    common = dict(out=str(out), threads=threads, command=command, num_envs=num_envs, record=record,
                  checkpoint_every=checkpoint_every, personalize=personalize, learner=learner)
    if not batch_runs:
        tasks = [Task(cells=(c,), resume=True, **common) for c in resume]  # type: ignore[arg-type]
        tasks += [Task(cells=(c,), resume=False, **common) for c in fresh]  # type: ignore[arg-type]
        return tasks, done
    from pfdrl_cli.training import resume_point

    # Interrupted cells resume batched too: cells of one group stopped at the same checkpoint
    # (one batched task, checkpointed together) continue as one learner again.
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    for c in resume:
        point = resume_point(c.run_dir(out)) or ("unreadable", c.seed)  # alone: its error names it
        groups.setdefault(("resume", c.group_key(), point), []).append(c)
    for c in fresh:
        groups.setdefault(("fresh", c.group_key()), []).append(c)
    tasks = [Task(cells=tuple(g), resume=key[0] == "resume", **common)  # type: ignore[arg-type]
             for key, g in groups.items()]
    return tasks, done


def _emit(cell: str, episodes_done: int, episodes_total: int) -> None:
    """Send a RunProgress to the driver, if this process has a channel to it (`_WORKER["emit"]`)."""
    emit = _WORKER.get("emit")
    if emit is not None:
        with contextlib.suppress(Exception):  # progress is never worth a run
            emit((cell, episodes_done, episodes_total))


def run_task(task: Task) -> list[dict[str, Any]]:
    """Worker entry point: train the task's cells (R = len(cells)), write their results files.

    One status row per cell: {"cell", "status", "wall_s"} with "error" when failed and
    "results_json" (the text of its results.json) when done."""
    import gc

    import torch

    torch.set_num_threads(task.threads)
    out = Path(task.out)
    t0 = time.perf_counter()
    if _STOP["flag"]:  # stopped before this task began: leave its cells as they are
        return [{"cell": asdict(c), "status": "interrupted", "wall_s": 0.0} for c in task.cells]
    _WORKER["busy"] = True
    try:
        return _train_cells(task, out)
    except Exception as e:  # reported per cell; the pool goes on with other tasks
        msg = f"{type(e).__name__}: {e}"
        return [{"cell": asdict(c), "status": "failed", "error": msg, "trace": traceback.format_exc(limit=5),
                 "wall_s": time.perf_counter() - t0} for c in task.cells]
    finally:
        _WORKER["busy"] = False
        if _orphaned():  # checkpointed, locks released: no one is left to take the result or a next task
            os._exit(1)
        # A worker runs task after task. The first torch optimizer of a process imports
        # torch._dynamo lazily, and that import leaves the call stack of the moment (the learner,
        # its replay buffers included) in a reference cycle: without a full collection here the
        # next task could allocate its buffers while this one's were still held.
        gc.collect()


def _segments(task: Task, out: Path) -> list[tuple[bool, list[Cell]]]:
    """The task's cells as they are on disk now (under their locks): (resume?, cells) per learner.

    Finished cells are left out; cells that checkpointed at the same point resume as one batched
    learner; the others (never checkpointed) start again together. A retried task (its first
    attempt killed) thus resumes what that attempt checkpointed.
    """
    from pfdrl_cli.training import resume_point

    resume: dict[Any, list[Cell]] = {}
    fresh: list[Cell] = []
    for c in task.cells:
        state = cell_state(c, out)
        if state == "resume":
            point = resume_point(c.run_dir(out)) or ("unreadable", c.seed)  # alone: its error names it
            resume.setdefault(point, []).append(c)
        elif state == "fresh":
            fresh.append(c)
    return [(True, g) for g in resume.values()] + ([(False, fresh)] if fresh else [])


def _train_cells(task: Task, out: Path) -> list[dict[str, Any]]:
    """Train the task's cells; a row per cell: "done" with results.json written, "interrupted" at a
    checkpoint, or "failed" (the cells of one learner fail together, the task's others go on)."""
    from pfdrl_cli.rundir import clear_run
    from pfdrl_cli.training import RunLock

    dirs = tuple(c.run_dir(out) for c in task.cells)
    rows: dict[Cell, dict[str, Any]] = {}
    with contextlib.ExitStack() as locks:
        for d in dirs:  # every cell's lock before anything in it is removed or written; lent to `train`
            d.mkdir(parents=True, exist_ok=True)
            locks.enter_context(RunLock(d, lend=True, wait_s=CELL_LOCK_WAIT_S))
        for resume, cells in _segments(task, out):
            t0 = time.perf_counter()
            try:
                if not resume:
                    for c in cells:  # a cell killed before its first checkpoint: start it again
                        clear_run(c.run_dir(out))
                status = _train_segment(task, out, cells, resume)
            except Exception as e:
                msg = f"{type(e).__name__}: {e}"
                rows.update({c: {"cell": asdict(c), "status": "failed", "error": msg,
                                 "trace": traceback.format_exc(limit=5), "wall_s": time.perf_counter() - t0}
                             for c in cells})
                continue
            rows.update({c: {"cell": asdict(c), "status": status, "wall_s": time.perf_counter() - t0}
                         for c in cells})
        for c in task.cells:
            row = rows.setdefault(c, {"cell": asdict(c), "status": "done", "wall_s": 0.0})  # finished before
            if row["status"] == "done":
                row["results_json"] = (c.run_dir(out) / RESULTS_FILE).read_text()
    return [rows[c] for c in task.cells]


def _train_segment(task: Task, out: Path, cells: list[Cell], resume: bool) -> str:
    """Train `cells` as one learner (resumed or fresh); "done" with results.json written, or "interrupted"."""
    from pfdrl_cli.learn import LearnerConfig
    from pfdrl_cli.record import open_log
    from pfdrl_cli.sim import load_scenario
    from pfdrl_cli.training import DoneEvent, EpisodeEvent, TrainSpec, resume_config, resume_point, train

    first = cells[0]
    dirs = tuple(c.run_dir(out) for c in cells)
    ids = [str(c.run_dir(Path("."))) for c in cells]
    sc = load_scenario(first.scenario, num_users=first.users, heterogeneity=first.heterogeneity)
    t0 = time.perf_counter()
    points = [resume_point(d) for d in dirs] if resume else []
    if not (points and all(p is not None and p[0] >= first.episodes for p in points)):
        # (every run checkpointed at its last episode, killed before results.json: nothing to
        # train, and no empty segment)
        options = dict(task.learner)
        if first.aggregate_every is not None:  # the cell's own period (compare --aggregate-every)
            options["aggregate_every"] = first.aggregate_every
        cfg = LearnerConfig.from_preset(first.preset, **options, algo=first.algo, alpha=first.alpha,
                                        personalize=task.personalize)
        evals: dict[str, Any] = {}  # a fresh cell: train's defaults for its --episodes
        if resume:  # a resumed cell keeps its own greedy-evaluation schedule, as train --resume does
            _, tr, _ = resume_config(open_log(dirs[0]))
            evals = {"eval_every": int(tr["eval_every"]), "eval_worlds": int(tr["eval_worlds"])}
        spec = TrainSpec(scenario=sc, learner=cfg, episodes=first.episodes, **evals,
                         seeds=tuple(c.seed for c in cells), run_dirs=dirs, num_envs=task.num_envs,
                         record=task.record, checkpoint_every=task.checkpoint_every, command=task.command,
                         preset=first.preset, resume=resume, extra_config={"compare_cell": asdict(first)})
        stopped = False
        for ev in train(spec, should_stop=lambda: _STOP["flag"]):
            if isinstance(ev, EpisodeEvent):
                _emit(ids[ev.run], ev.episodes_done, ev.episodes_total)
            stopped |= isinstance(ev, DoneEvent) and ev.status != "finished"
        if stopped:
            return "interrupted"
    wall = time.perf_counter() - t0
    for c, d in zip(cells, dirs, strict=True):
        log = open_log(d)
        # the learned alpha_n's course, for the algorithms the registry says learn it (apf-maddpg)
        metrics = log.train_metrics()
        learner_table = resume_config(log)[0]  # the config the run trained with, for the report
        alpha = [m["alpha"] for m in metrics] if "alpha" in algorithm(c.algo).traces else None
        write_results(d, c, log.episodes(), wall / len(cells),
                      {"alpha": alpha, "scenario": sc.to_dict(), "learner": learner_table,
                       "comm_bytes": comm_per_episode(log.episodes(), metrics)},
                      local_return=local_returns(log), evaluations=log.evaluations())
    return "done"


@dataclass(frozen=True)
class RunProgress:
    """One run's episodes so far (see the module docstring): `cell` is its directory relative to --out."""

    cell: str
    episodes_done: int
    episodes_total: int


@dataclass
class Progress:
    done: int
    failed: int
    running: int
    total: int
    rows: list[dict[str, Any]]


def execute(tasks: list[Task], *, jobs: int | None, backend: str, address: str | None,
            on_start: Callable[[int], None] | None = None) -> Iterator[Progress | RunProgress]:
    """Run tasks; yields RunProgress events as workers report episodes and a Progress after each
    finished task. `jobs`: tasks at once [default: the CPU cores; on an existing Ray cluster, its CPUs]."""
    total = sum(len(t.cells) for t in tasks)
    if not tasks:
        yield Progress(0, 0, 0, 0, [])
        return
    if backend == "ray":
        yield from _execute_ray(tasks, jobs, address, total)
        return
    jobs = jobs or os.cpu_count() or 1
    _STOP["flag"] = False
    if jobs == 1:
        yield from _execute_here(tasks, total)
        return
    yield from _execute_pool(tasks, jobs, total)


def _received(rows: list[dict[str, Any]], out: Path) -> list[dict[str, Any]]:
    """Status rows as the driver keeps them: a done cell's results.json (through the object store on
    Ray) written into --out when it is not there or holds other text (a worker without --out's file
    system; a re-run with another --episodes resumed the cell in the worker's directory)."""
    from pfdrl_cli.atomic import atomic_write
    from pfdrl_cli.rundir import own_dir

    for r in rows:
        text = r.pop("results_json", None)
        if text is None:
            continue
        d = Cell(**r["cell"]).run_dir(out)
        path = d / RESULTS_FILE
        if not path.is_file() or path.read_text() != text:
            with own_dir(d, kind="run", doing="writing a compare cell into it"):
                atomic_write(d / RESULTS_FILE, text)
    return rows


def _execute_here(tasks: list[Task], total: int) -> Iterator[Progress | RunProgress]:
    """One job: the tasks one after another in a thread of this process, which reports through a queue."""
    import queue

    events: queue.Queue[tuple[str, Any]] = queue.Queue()

    def work() -> None:
        try:
            for t in tasks:
                events.put(("rows", run_task(t)))
        except BaseException as e:  # noqa: BLE001 (re-raised in the driver)
            events.put(("error", e))
        finally:
            events.put(("end", None))

    old = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    _WORKER["emit"] = lambda ev: events.put(("event", ev))
    worker = threading.Thread(target=work, name="pfdrl-compare-task", daemon=True)
    rows: list[dict[str, Any]] = []
    try:
        worker.start()
        while True:
            kind, item = events.get()
            if kind == "event":
                yield RunProgress(*item)
            elif kind == "rows":
                rows.extend(_received(item, Path(tasks[0].out)))
                yield _progress(rows, total, running=0)
            elif kind == "error":
                raise item
            else:
                break
    finally:
        _STOP["flag"] = _STOP["flag"] or worker.is_alive()  # the consumer left early: stop at the next episode
        worker.join()
        _WORKER["emit"] = None
        for s, h in old.items():
            signal.signal(s, h)


def _drain(q: Any) -> Iterator[RunProgress]:
    import queue

    while True:
        try:
            item = q.get_nowait()
        except (queue.Empty, OSError, EOFError):
            return
        yield RunProgress(*item)


def _execute_pool(tasks: list[Task], jobs: int, total: int) -> Iterator[Progress | RunProgress]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    futures: dict[Any, Task] = {}
    pools: list[ProcessPoolExecutor] = []
    rows: list[dict[str, Any]] = []

    def stop(signum: int, frame: Any) -> None:  # installed before the pool exists: no window
        request_stop()
        for f in list(futures):
            f.cancel()  # not started yet: never starts
        for pool in pools:
            for p in list(getattr(pool, "_processes", {}).values()):  # started: checkpoint and stop
                try:
                    os.kill(p.pid, signal.SIGTERM)
                except (ProcessLookupError, OSError):
                    pass

    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                 initargs=(os.getpid(), events)) as pool:
            pools.append(pool)
            for t in tasks:
                futures[pool.submit(run_task, t)] = t
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                yield from _drain(events)
                for fut in finished:
                    try:
                        rows.extend(_received(fut.result(), Path(futures[fut].out)))
                    except (CancelledError, BrokenProcessPool):
                        if not _STOP["flag"]:
                            raise
                        rows.extend({"cell": asdict(c), "status": "interrupted", "wall_s": 0.0}
                                    for c in futures[fut].cells)
                    yield _progress(rows, total, running=min(jobs, sum(not f.done() for f in futures)))
            yield from _drain(events)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        events.close()


def _progress(rows: list[dict[str, Any]], total: int, running: int) -> Progress:
    failed = sum(r["status"] == "failed" for r in rows)
    done = sum(r["status"] == "done" for r in rows)
    return Progress(done, failed, running, total, rows)


# A Ray task whose worker process dies (a killed worker, a lost node) runs again this many times,
# resuming from its last checkpoint; then its cells are reported failed.
RAY_TASK_RETRIES = 3
RAY_TOKEN_FILE = ".pfdrl-ray-token"  # in --out: a worker that reads this compare's token there shares --out


def ray_placement(tasks: list[Task]) -> tuple[dict[str, Any], list[Task]]:
    """Ray's resource request per task, and the tasks as they must run under it.

    A task asks for as many CPUs as it runs torch threads (`Task.threads`; the task sets its
    threads from what Ray assigned). A task on `cuda[:K]` asks for one whole GPU as well: without
    it Ray hides every GPU from the task (CUDA_VISIBLE_DEVICES=""). Ray picks the GPU and shows
    the task only that one, as cuda:0, so the device becomes plain "cuda" (cuda:K names a GPU of
    the driver's machine, which means nothing on the node that runs the task).
    """
    cpus = max((t.threads for t in tasks), default=1)
    device = str(dict(tasks[0].learner).get("device", "cpu")) if tasks else "cpu"
    if not device.startswith("cuda"):
        return {"num_cpus": cpus}, tasks
    placed = [replace(t, learner=tuple((k, "cuda" if k == "device" else v) for k, v in t.learner)) for t in tasks]
    return {"num_cpus": cpus, "num_gpus": 1}, placed


def code_identity() -> str:
    """This process's pfdrl: its version and a fingerprint of the package's files (code and data)."""
    return _code_identity()


@functools.lru_cache(maxsize=1)
def _code_identity() -> str:
    import hashlib

    import pfdrl_cli

    root = Path(pfdrl_cli.__file__).parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".pyo"):
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return f"pfdrl {pfdrl_cli.__version__} (files {h.hexdigest()[:12]})"


def _ray_task(task: Task, driver_code: str, sink: Any) -> list[dict[str, Any]]:
    """A Ray task: the version handshake, torch threads from the CPUs Ray assigned, --out or a
    directory of this node, progress to the driver's sink actor; then `run_task`."""
    import socket

    import ray

    here = code_identity()
    if here != driver_code:
        import pfdrl_cli

        msg = (f"the Ray worker on {socket.gethostname()} runs {here} from {Path(pfdrl_cli.__file__).parent}, "
               f"not the driver's {driver_code}: install the driver's pfdrl on every node")
        return [{"cell": asdict(c), "status": "failed", "error": msg, "wall_s": 0.0} for c in task.cells]
    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU")
    task, node_dir = worker_out(replace(task, threads=max(1, int(cpus or task.threads))))
    _WORKER["emit"] = lambda ev: sink.put.remote(ev)
    try:
        rows = run_task(task)
    finally:
        _WORKER["emit"] = None
    if node_dir is not None:
        for r in rows:
            r["node_dir"] = node_dir
    return rows


def worker_out(task: Task) -> tuple[Task, str | None]:
    """Where a Ray worker writes the task's run directories: the driver's --out when it reads this
    compare's token there (a shared file system), else a directory of its own node under the temp
    directory, keyed by the token (a retry on the same node resumes there); "host:path" of that one."""
    import socket
    import tempfile

    try:
        if (Path(task.out) / RAY_TOKEN_FILE).read_text().strip() == task.token:
            return task, None
    except OSError:
        pass
    local = Path(tempfile.gettempdir()) / "pfdrl-ray" / task.token
    return replace(task, out=str(local)), f"{socket.gethostname()}:{local}"


class _Sink:
    """The driver's progress mailbox on Ray (an actor): workers put (cell, done, total), the driver drains."""

    def __init__(self) -> None:
        self.events: list[tuple[str, int, int]] = []

    def put(self, event: tuple[str, int, int]) -> None:
        self.events.append(event)

    def drain(self) -> list[tuple[str, int, int]]:
        out, self.events = self.events, []
        return out


def ray_address(address: str | None) -> str | None:
    """The cluster to join: --address, else RAY_ADDRESS (as `ray job submit` sets it), else None (private)."""
    return address or os.environ.get("RAY_ADDRESS") or None


def _cluster_cpus_per_task(ray: Any, jobs: int | None) -> int:
    """On an existing cluster: the cluster's CPUs shared by `jobs` tasks at once (1 each by default),
    at most the CPUs of its smallest node, so that every node can run any task."""
    nodes = [n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")]
    nodes = [int(c) for c in nodes if c >= 1] or [1]
    if not jobs:
        return 1
    return max(1, min(min(nodes), sum(nodes) // jobs))


def _execute_ray(tasks: list[Task], jobs: int | None, address: str | None,
                 total: int) -> Iterator[Progress | RunProgress]:
    """Each task as a Ray task (see the module docstring). Without an address pfdrl starts a private
    local Ray instance (127.0.0.1 only, no dashboard) with the CPUs of --jobs tasks and shuts it down
    at the end."""
    try:
        import ray
    except ImportError:
        from pfdrl_cli.errors import UsageError

        raise UsageError("--backend ray needs the [ray] extra: pip install 'pfdrl[ray]'") from None
    import hashlib
    import socket

    from pfdrl_cli.atomic import atomic_write

    started = False
    cluster = ray_address(address)
    if not ray.is_initialized():
        if cluster:
            ray.init(address=cluster, log_to_driver=False, configure_logging=False)
        else:
            ray.init(num_cpus=(jobs or os.cpu_count() or 1) * tasks[0].threads, include_dashboard=False,
                     _node_ip_address="127.0.0.1", log_to_driver=False, configure_logging=False)
            started = True
    sink: Any = None
    try:
        if cluster:
            threads = _cluster_cpus_per_task(ray, jobs)
            tasks = [replace(t, threads=threads) for t in tasks]
        out = Path(tasks[0].out)
        # this --out of this driver's machine: a re-run finds a node's own directories again
        token = hashlib.sha256(f"{socket.gethostname()}:{out.resolve()}".encode()).hexdigest()[:16]
        atomic_write(out / RAY_TOKEN_FILE, token + "\n")
        tasks = [replace(t, token=token, out=str(Path(t.out).resolve())) for t in tasks]
        options, tasks = ray_placement(tasks)
        remote = ray.remote(**options, max_retries=RAY_TASK_RETRIES, retry_exceptions=False)(_ray_task)
        sink = ray.remote(num_cpus=0)(_Sink).remote()
        code = code_identity()
        refs = {remote.remote(t, code, sink): t for t in tasks}
        pending = list(refs)
        rows: list[dict[str, Any]] = []
        in_flight = len(tasks) if jobs is None else jobs
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ev in ray.get(sink.drain.remote()):
                yield RunProgress(*ev)
            for ref in ready:
                try:
                    got = ray.get(ref)
                except ray.exceptions.RayError as e:  # retries spent, a lost object, a worker without pfdrl
                    msg = _ray_error(e)
                    got = [{"cell": asdict(c), "status": "failed", "error": msg, "wall_s": 0.0}
                           for c in refs[ref].cells]
                rows.extend(_received(got, out))
                yield _progress(rows, total, running=min(in_flight, len(pending)))
        for ev in ray.get(sink.drain.remote()):
            yield RunProgress(*ev)
    finally:
        if sink is not None:
            with contextlib.suppress(Exception):
                ray.kill(sink)
        if started:
            ray.shutdown()


def _ray_error(e: Exception) -> str:
    """One line for a Ray task that failed for good."""
    text = str(e).strip().splitlines()
    last = next((line for line in reversed(text) if line.strip()), type(e).__name__)
    if "No module named 'pfdrl_cli'" in str(e):
        return f"{type(e).__name__}: a Ray worker has no pfdrl installed: install the driver's pfdrl on every node"
    import ray

    lost = isinstance(e, (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                          ray.exceptions.ObjectLostError))
    return f"{type(e).__name__}{f' (after {RAY_TASK_RETRIES} retries)' if lost else ''}: {last.strip()}"
