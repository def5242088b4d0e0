"""Peak RSS of a batched compare task against its replay buffers (issue #6: <= buffers + 500 MB).

    python benchmarks/memory_bench.py [--runs 10] [--fill 60000] [--scenario paper-45]

Builds the learner of one batched task (R runs, the default CPU preset: 100,000 transitions per
run, preallocated), fills every run's buffer with `--fill` transitions (60,000 = the 300-episode
default budget) and writes the task's checkpoint with the training loop's own `_checkpoint` (R
resume files with the buffers, the step that used to double the peak). Prints the peak RSS of the
process (ru_maxrss) after the fill and after the checkpoint, each minus the buffers' bytes, and
the peak of a fresh process that resumes the task from those files with the training loop's own
`_resume` (which also recomputes the ego orders the files leave out). Training itself allocates
nothing that grows with the buffer (batch_bench.py measures it).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pfdrl_cli import training
from pfdrl_cli.learn import LearnerConfig, StackedMaddpg
from pfdrl_cli.sim import UavMecEnv, load_scenario


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


class _NoLog:
    """The log's checkpoint attachment is a few hundred KB of networks; only the resume files count."""

    def write_checkpoint(self, *args: object, **kwargs: object) -> None:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--fill", type=int, default=60_000)
    ap.add_argument("--scenario", default="paper-45")
    ap.add_argument("--resume-from", type=Path, default=None, help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = load_scenario(args.scenario)
    env = UavMecEnv(sc, num_envs=1, seed=0)
    if args.resume_from is not None:
        learner = StackedMaddpg(LearnerConfig(), env.obs_index, env.state_dim, seeds=list(range(args.runs)))
        t0 = time.perf_counter()
        training._resume(learner, [training._Run(i, i, args.resume_from / f"s{i}") for i in range(args.runs)])
        mb = learner.buffer.nbytes / 2**20
        print(f"{peak_mb():.0f} {mb:.0f} {time.perf_counter() - t0:.1f} {len(learner.buffer)}")
        return
    # filled 100 transitions per add (training adds E per slot): 1,000 at once made the ego
    # orders' store-time sort hold ~100 MB of temporaries, which training never does
    R, S, N, E = args.runs, env.state_dim, sc.num_uavs, 100
    cfg = LearnerConfig()
    learner = StackedMaddpg(cfg, env.obs_index, S, seeds=list(range(R)))
    buffer_mb = learner.buffer.nbytes / 2**20  # the floats and the ego orders
    rng = np.random.default_rng(0)
    s = rng.standard_normal((R, E, S)).astype(np.float32)
    a = rng.uniform(-1, 1, (R, E, N, 2)).astype(np.float32)
    r = rng.standard_normal((R, E, N)).astype(np.float32)
    for _ in range(args.fill // E):
        learner.buffer.add(s, a, r, s, np.zeros((R, E), dtype=bool))
    after_fill = peak_mb()
    with tempfile.TemporaryDirectory() as tmp:
        runs = [training._Run(i, i, Path(tmp) / f"s{i}") for i in range(R)]
        for run in runs:
            run.run_dir.mkdir()
            run.episodes_done = 300
        spec = training.TrainSpec(scenario=sc, learner=cfg, episodes=300, seeds=tuple(range(R)),
                                  run_dirs=tuple(run.run_dir for run in runs))
        t0 = time.perf_counter()
        training._checkpoint(learner, runs, [_NoLog() for _ in runs], 0, spec, 0.0)
        ckpt_s = time.perf_counter() - t0
        resume_mb = sum((run.run_dir / training.RESUME_FILE).stat().st_size for run in runs) / 2**20
        after_ckpt = peak_mb()
        child = subprocess.run([sys.executable, __file__, "--resume-from", tmp, "--runs", str(R),
                                "--scenario", args.scenario], capture_output=True, text=True, check=True)
        resume_peak, resume_buf, resume_s, resumed = child.stdout.split()
    print(f"{args.scenario}, R = {R} runs, {len(learner.buffer):,} of {cfg.buffer_size:,} transitions per run")
    print(f"replay buffers (preallocated): {buffer_mb:,.0f} MB; resume files written: {resume_mb:,.0f} MB "
          f"in {ckpt_s:.1f} s")
    print(f"peak RSS after filling:        {after_fill:,.0f} MB = buffers + {after_fill - buffer_mb:,.0f} MB")
    print(f"peak RSS after the checkpoint: {after_ckpt:,.0f} MB = buffers + {after_ckpt - buffer_mb:,.0f} MB "
          f"(target: buffers + 500 MB)")
    print(f"peak RSS of a fresh process resuming it ({resumed} transitions per run, {float(resume_s):.1f} s): "
          f"{float(resume_peak):,.0f} MB = buffers + {float(resume_peak) - float(resume_buf):,.0f} MB")


if __name__ == "__main__":
    main()
