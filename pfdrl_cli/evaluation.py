"""Load a trained policy from a run directory or MCAP log for greedy evaluation.

Checkpoints are read only through the record layer's safetensors path (never pickle); the
actor of the chosen checkpoint (latest by default) becomes a deterministic numpy policy.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pfdrl_cli.errors import DataError, UsageError
from pfdrl_cli.sim import Scenario
from pfdrl_cli.sim.shield import shielded

_CKPT = re.compile(r"^ep(\d+)$")


@dataclass(frozen=True)
class TrainedPolicy:
    scenario: Scenario
    algo: str
    seed: int
    checkpoint: str
    policy: Any  # (obs [E, N, obs_dim], slot t) -> action [E, N, 2] float32
    config: dict[str, Any]


def latest_checkpoint(names: list[str]) -> str | None:
    numbered = [(int(m.group(1)), n) for n in names if (m := _CKPT.match(n))]
    return max(numbered)[1] if numbered else None


def load_trained_policy(path: Path, checkpoint: str | None = None) -> TrainedPolicy:
    import torch

    from pfdrl_cli.learn import greedy_policy
    from pfdrl_cli.learn.config import stored_absent
    from pfdrl_cli.record import open_log

    log = open_log(path)
    names = log.checkpoint_names()
    if not names:
        raise DataError(f"{path}: holds no checkpoint (was it recorded by pfdrl train?)")
    name = checkpoint or latest_checkpoint(names) or names[-1]
    if name not in names:
        raise UsageError(f"--checkpoint: '{name}' is not in {path} (available: {', '.join(names)})")
    arrays, _meta = log.load_checkpoint(name)  # safetensors only, CRC-checked, finite
    sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
    meta = log.metadata
    learner = meta["config"].get("learner")
    if not isinstance(learner, dict):
        raise DataError(f"{path}: its pfdrl.run config has no learner table (not a log of pfdrl train)")
    sc: Scenario = log.scenario
    try:  # a checkpoint is data: tensors of any shape or dtype, a scalar, a config of any JSON
        policy = greedy_policy(sd)
        if learner.get("shield", stored_absent({})["shield"]) == "map":  # runs from before the shield have none
            policy = shielded(policy, sc)
        policy(np.zeros((1, sc.num_uavs, sc.obs_dim)), 0)
    except (IndexError, KeyError, RuntimeError, TypeError, ValueError) as e:
        why = " ".join(str(e).split())[:300]
        raise DataError(f"{path}: checkpoint {name} does not fit the logged scenario or is not a pfdrl actor "
                        f"({type(e).__name__}: {why})") from None
    return TrainedPolicy(scenario=sc, algo=str(meta["algo"]), seed=int(meta["seed"]), checkpoint=name,
                         policy=policy, config=meta["config"])
