"""keep_freed_memory: a gradient step reuses the previous step's memory instead of faulting it in."""

from __future__ import annotations

import resource

import numpy as np
import pytest

from pfdrl_cli.heap import keep_freed_memory
from pfdrl_cli.learn import LearnerConfig, StackedMaddpg
from pfdrl_cli.sim import physics as ph


def test_gradient_steps_reuse_freed_memory_instead_of_faulting_it_in_again() -> None:
    if not keep_freed_memory():
        pytest.skip("no glibc mallopt here")
    assert keep_freed_memory()  # idempotent
    N, M, R = 4, 45, 10  # a compare task's batch: the sizes where glibc's own thresholds fall short
    S = 2 * N + 2 * M
    rng = np.random.default_rng(0)
    lr = StackedMaddpg(LearnerConfig(batch_size=256, buffer_size=500, warmup_steps=0, update_every=1,
                                     updates_per_step=1), ph.observation_index(N, M), S, seeds=list(range(R)))
    states = rng.uniform(-1, 1, (R, 500, S)).astype(np.float32)
    lr.buffer.add(states, rng.uniform(-1, 1, (R, 500, N, 2)), rng.normal(size=(R, 500, N)),
                  np.roll(states, 1, axis=1), np.zeros((R, 500)))
    for step in range(1, 11):  # warm: the heap grows to what a step needs
        lr.maybe_update(step)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for step in range(11, 21):
        lr.maybe_update(step)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    # without the setting these 10 steps fault their activations in again: 13,385 faults
    # measured in a fresh process (~1,300 per step). With it what the previous step freed is
    # reused; the bound leaves room for stray faults of a long test process (384 seen in CI)
    assert faults < 1_500, faults
