"""The log contract's message types (docs/log-format.md) and their fixed-point precisions.

Messages are protobuf (measured against orjson JSON in docs/log-format.md: 280 vs 360 B per
slot at M = 45 at equal precision). The schemas are built here in code as a `FileDescriptorProto` rather than from a
.proto file so the package needs no protoc step; the descriptor is what the MCAP schema record
carries (a serialised `FileDescriptorSet`), so any protobuf reader (mcap-protobuf-support,
Foxglove) decodes the messages without pfdrl.

Precision (the only place it is defined; writer, reader and `replay --verify` all use it):
  - positions (`uav_xy`, `user_xy`, `initial_*`): uint32 fixed-point, 1 unit = POSITION_M metres;
  - `action`: float32, exactly the array passed to `env.step` (rollouts cast actions to float32);
  - `reward`, `rate_bps`, `energy_*_j` per slot: float32;
  - episode summaries and training metrics: float64.
"""

from __future__ import annotations

import dataclasses
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

if TYPE_CHECKING:
    from pfdrl_cli.sim.scenario import Scenario

PACKAGE = "pfdrl"
PROTO_FILE = "pfdrl/log.proto"
STEP_TOPIC = "/pfdrl/step"
EPISODE_TOPIC = "/pfdrl/episode"
TRAIN_TOPIC = "/pfdrl/train"
SCENE_TOPIC = "/foxglove/scene"
METADATA_NAME = "pfdrl.run"
# The `log_format` metadata value. 2 (pfdrl 0.2): log times are anchored to the wall clock
# (`log_time_origin_ns`), /foxglove/scene is protobuf and /pfdrl/train holds the learner's named
# metrics (`metrics`, whatever its update reports); 1 (pfdrl 0.1): log times counted from 0,
# /foxglove/scene was JSON and /pfdrl/train had five fixed fields. The reader reads both (pfdrl
# never decodes /foxglove/* itself).
LOG_FORMAT = "2"
# Greedy evaluations during training (`train --eval-every`) are episodes of their own, numbered
# EVAL_EPISODE_BASE + K * EVAL_WORLDS_MAX + w for world w after K training episodes: above every
# training episode number (at most limits.EPISODES_MAX), unique in the run, and the same number
# when a resumed run evaluates the same point again.
EVAL_EPISODE_BASE = 10**9
EVAL_WORLDS_MAX = 1000
CHECKPOINT_PREFIX = "checkpoint/"
CHECKPOINT_SUFFIX = ".safetensors"
SAFETENSORS_MEDIA_TYPE = "application/x-safetensors"

# 0.1 m per unit: users move <= 2 m per slot on a 200 m area, so a decimetre is far below what
# a plot or the terminal map can show, and it saves ~40 B per slot against centimetres at M = 45
# (docs/log-format.md has the measurement). Exactness is kept where it matters: `replay --verify`
# quantises the re-simulated positions with `quantise_xy` before comparing.
POSITION_M = 0.1
POSITION_UNIT = "dm"

F = descriptor_pb2.FieldDescriptorProto
_SCALAR, _REPEATED = F.LABEL_OPTIONAL, F.LABEL_REPEATED

# (name, protobuf type or the name of a message below, repeated) in field-number order; field
# numbers are 1.. in this order and must never be reused (append new fields at the end).
STEP_FIELDS: list[tuple[str, int | str, bool]] = [
    ("episode", F.TYPE_UINT64, False),
    ("t", F.TYPE_UINT32, False),
    ("uav_xy", F.TYPE_UINT32, True),  # [N*2] x0 y0 x1 y1 ..., POSITION_M per unit
    ("user_xy", F.TYPE_UINT32, True),  # [M*2]
    ("action", F.TYPE_FLOAT, True),  # [N*2] float32, bit-exact
    ("reward", F.TYPE_FLOAT, True),  # [N] eq 7
    ("rate_bps", F.TYPE_FLOAT, True),  # [N] R_n(t), eq 3
    ("served", F.TYPE_SINT32, True),  # [M] serving UAV index or -1
    ("energy_flight_j", F.TYPE_FLOAT, True),  # [N] eq 4
    ("energy_compute_j", F.TYPE_FLOAT, True),  # [N] eq 5
    ("violations", F.TYPE_UINT32, True),  # [N] count of 6b-6e broken this slot
]
EPISODE_FIELDS: list[tuple[str, int | str, bool]] = [
    ("episode", F.TYPE_UINT64, False),
    ("phase", F.TYPE_STRING, False),
    ("env_seed", F.TYPE_UINT64, False),
    ("initial_uav_xy", F.TYPE_UINT32, True),
    ("initial_user_xy", F.TYPE_UINT32, True),
    ("return", F.TYPE_DOUBLE, True),  # [N] sum of eq 7 rewards
    ("avg_rate_bps", F.TYPE_DOUBLE, False),  # objective 6a: mean R_n(t) over UAVs and slots
    ("energy_j", F.TYPE_DOUBLE, True),  # [N] flight + compute
    ("violations", F.TYPE_UINT32, True),  # [N] totals
    ("wall_s", F.TYPE_DOUBLE, False),
    ("slots", F.TYPE_UINT32, False),  # slots stepped (episode_slots unless cut short)
    ("steps_recorded", F.TYPE_BOOL, False),  # whether /pfdrl/step holds this episode's slots
    # a greedy evaluation during training (episode >= EVAL_EPISODE_BASE): the training episodes
    # its actors had trained on (checkpoint ep<trained_episodes>) and its standard evaluation world
    ("trained_episodes", F.TYPE_UINT64, False),
    ("world", F.TYPE_UINT32, False),
    # [N] each UAV's own term of eq 7 summed over slots (the team mean dropped): who earned the
    # reward, for Fig. 3 without the slots; logs before it have it empty
    ("local_return", F.TYPE_DOUBLE, True),
]
TRAIN_FIELDS: list[tuple[str, int | str, bool]] = [
    ("episode", F.TYPE_UINT64, False),
    # fields 2-6: what log format 1 (pfdrl 0.1) wrote; empty from format 2 on, which writes `metrics`
    ("critic_loss", F.TYPE_DOUBLE, True),
    ("actor_loss", F.TYPE_DOUBLE, True),
    ("noise_std", F.TYPE_DOUBLE, False),
    ("alpha", F.TYPE_DOUBLE, True),
    ("comm_bytes", F.TYPE_UINT64, False),
    ("metrics", "TrainMetric", True),  # every metric of the episode, by name (log format 2)
]
TRAIN_METRIC_FIELDS: list[tuple[str, int | str, bool]] = [
    ("name", F.TYPE_STRING, False),
    ("values", F.TYPE_DOUBLE, True),  # [1] for a number per run, [N] for one per agent
    ("per_agent", F.TYPE_BOOL, False),
]
MESSAGES = {"Step": STEP_FIELDS, "Episode": EPISODE_FIELDS, "Train": TRAIN_FIELDS, "TrainMetric": TRAIN_METRIC_FIELDS}


def file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PACKAGE, syntax="proto3")
    for msg_name, fields in MESSAGES.items():
        m = fdp.message_type.add(name=msg_name)
        for number, (name, typ, repeated) in enumerate(fields, start=1):
            label = _REPEATED if repeated else _SCALAR
            if isinstance(typ, str):  # a message of this file
                m.field.add(name=name, number=number, type=F.TYPE_MESSAGE, type_name=f".{PACKAGE}.{typ}", label=label)
            else:
                m.field.add(name=name, number=number, type=typ, label=label)
    return fdp


@cache
def schema_bytes() -> bytes:
    """The serialised FileDescriptorSet an MCAP protobuf schema record carries."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_descriptor())
    return fds.SerializeToString(deterministic=True)


@cache
def message_classes() -> dict[str, Any]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor())
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name in MESSAGES
    }


def eval_episode_number(trained_episodes: int, world: int) -> int:
    """The episode number of world `world`'s greedy evaluation after `trained_episodes` training episodes."""
    return EVAL_EPISODE_BASE + int(trained_episodes) * EVAL_WORLDS_MAX + int(world)


def is_training_eval(episode: int) -> bool:
    """Whether an episode number is a greedy evaluation during training (not a run's own episode)."""
    return int(episode) >= EVAL_EPISODE_BASE


def full_name(message: str) -> str:
    return f"{PACKAGE}.{message}"


# ---------------------------------------------------------------------------------------------
# quantisation: one definition shared by the writer and `replay --verify`


def quantise_xy(xy_m: np.ndarray) -> np.ndarray:
    """Metres -> uint32 fixed-point units of POSITION_M (round half to even, like np.rint)."""
    q = np.rint(np.asarray(xy_m, dtype=np.float64) / POSITION_M)
    if q.size and q.min() < 0:
        # the simulator keeps positions in [0, L]; a negative one is a bug upstream, not data
        raise ValueError("positions must be >= 0 m to be logged (the area is [0, L]^2)")
    return q.astype(np.uint32)


def dequantise_xy(q: np.ndarray) -> np.ndarray:
    """uint32 fixed-point -> metres (float64)."""
    return np.asarray(q, dtype=np.float64) * POSITION_M


def as_f32(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


# Per-slot fields as the log holds them: name -> (dtype after quantisation, per-slot shape key)
STEP_ARRAYS = {
    "uav_xy": "N2",
    "user_xy": "M2",
    "action": "N2",
    "reward": "N",
    "rate_bps": "N",
    "served": "M",
    "energy_flight_j": "N",
    "energy_compute_j": "N",
    "violations": "N",
}


def quantise_step(
    uav_xy: np.ndarray,
    user_xy: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    rate_bps: np.ndarray,
    served: np.ndarray,
    energy_flight_j: np.ndarray,
    energy_compute_j: np.ndarray,
    violations: np.ndarray,
) -> dict[str, np.ndarray]:
    """Full-precision slot arrays (any leading shape) -> exactly the values the log stores."""
    return {
        "uav_xy": quantise_xy(uav_xy),
        "user_xy": quantise_xy(user_xy),
        "action": as_f32(action),
        "reward": as_f32(reward),
        "rate_bps": as_f32(rate_bps),
        "served": np.asarray(served).astype(np.int32),
        "energy_flight_j": as_f32(energy_flight_j),
        "energy_compute_j": as_f32(energy_compute_j),
        "violations": np.asarray(violations).astype(np.uint32),
    }


def episode_summary(
    reward: np.ndarray,
    rate_bps: np.ndarray,
    energy_flight_j: np.ndarray,
    energy_compute_j: np.ndarray,
    violations: np.ndarray,
    scenario: Scenario,
) -> dict[str, Any]:
    """Summaries of one episode from its full-precision [T, N] slot arrays (float64).

    One function for the writer and for verification, so both sum in the same order.
    `local_return` [N] is eq 7 with `reward_sharing = "local"` summed over slots: UAV n's own
    R_n / R_max - E_n / e_max - epsilon_n, so its mean over UAVs is the team return's.
    """
    from pfdrl_cli.sim import physics

    reward = np.ascontiguousarray(reward, dtype=np.float64)
    rate = np.ascontiguousarray(rate_bps, dtype=np.float64)
    energy = np.ascontiguousarray(energy_flight_j, dtype=np.float64) + np.ascontiguousarray(
        energy_compute_j, dtype=np.float64
    )
    local = dataclasses.replace(scenario, reward_sharing="local")
    return {
        "return": reward.sum(axis=0),
        "avg_rate_bps": float(rate.mean()) if rate.size else 0.0,
        "energy_j": energy.sum(axis=0),
        "violations": np.asarray(violations, dtype=np.int64).sum(axis=0),
        "local_return": physics.reward(rate, energy, np.asarray(violations), local).sum(axis=0),
    }


def summary_row(episode: int, phase: str, env_seed: int, summ: dict[str, Any], wall_s: float, slots: int,
                steps_recorded: bool) -> dict[str, Any]:
    """An episode's summary as the writer returns it and `RunLog.episodes()` reads it back (JSON types)."""
    return {
        "episode": episode,
        "phase": phase,
        "env_seed": env_seed,
        "return": summ["return"].tolist(),
        "avg_rate_bps": summ["avg_rate_bps"],
        "energy_j": summ["energy_j"].tolist(),
        "violations": summ["violations"].tolist(),
        "local_return": summ["local_return"].tolist(),
        "wall_s": wall_s,
        "slots": slots,
        "steps_recorded": steps_recorded,
    }
