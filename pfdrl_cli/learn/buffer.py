"""Replay buffer of R runs: preallocated float32 rings holding the global state once.

Layout (R runs, capacity C, state_dim S, N agents):
    state [R, C, S], action [R, C, N, 2], reward [R, C, N], next_state [R, C, S], terminated [R, C],
    steps [R, C] (slots between state and next_state: 1, or up to n for n-step returns),
    slot [R, C] (the episode slot t of `state`, 0-based; next_state's is slot + steps).
Observations are never stored: o_n = s[obs_index[n]] is gathered at sample time. All runs
advance together (each `add` writes E transitions to every run), so `ptr`/`size` are shared.
The buffer knows no layout of the states it holds: what an encoding wants precomputed per
transition (the ego encoding's user orders) it declares as `DerivedField`s, computed from the
stored field when a transition is stored and again after a load (they are not checkpointed).

Sampling is counter-based: index (r, b) of draw k is a splitmix64 hash of (run key r, k * B + b),
so it needs no generator object, has no Python loop over runs, gives run r the same indices
whether it is trained alone or stacked with others, and its whole state is (keys, counter).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

_M64 = (1 << 64) - 1


def _i64(c: int) -> int:
    """An unsigned 64-bit constant as the signed int64 with the same bits."""
    return c - (1 << 64) if c >= 1 << 63 else c


_GOLDEN, _MIX1, _MIX2 = _i64(0x9E3779B97F4A7C15), _i64(0xBF58476D1CE4E5B9), _i64(0x94D049BB133111EB)


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64 bits."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """The splitmix64 finaliser on int64 tensors (two's-complement wrap-around arithmetic)."""
    z = x + _GOLDEN
    z = (z ^ _shr(z, 30)) * _MIX1
    z = (z ^ _shr(z, 27)) * _MIX2
    return z ^ _shr(z, 31)


def splitmix64_ref(x: int) -> int:
    """Pure-Python splitmix64 (unsigned), the reference for tests."""
    z = (x + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def run_keys(seeds: torch.Tensor) -> torch.Tensor:
    """Per-run sampling keys [R] int64 from the run seeds [R]."""
    return splitmix64(splitmix64(seeds.to(torch.int64)) ^ 0x5EED)


@dataclass(frozen=True)
class DerivedField:
    """A per-transition array computed from a stored field when a transition is stored.

    `compute` maps the source field's values [R, E, *source shape] (float32) to [R, E, *shape]
    of `dtype`; it must be a function of those values alone (the buffer recomputes it after a
    load instead of checkpointing it)."""

    source: str  # one of ReplayBuffer.FIELDS
    shape: tuple[int, ...]
    dtype: torch.dtype
    compute: Callable[[torch.Tensor], torch.Tensor]

    @property
    def nbytes(self) -> int:
        """Bytes per transition."""
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize


@dataclass
class Batch:
    state: torch.Tensor  # [R, B, S]
    action: torch.Tensor  # [R, B, N, 2]
    reward: torch.Tensor  # [R, B, N]
    next_state: torch.Tensor  # [R, B, S]
    terminated: torch.Tensor  # [R, B] float32 in {0, 1}
    steps: torch.Tensor  # [R, B] float32: k of the k-step return in `reward` (1 for 1-step)
    slot: torch.Tensor  # [R, B] float32: the episode slot t of `state` (next_state's: slot + steps)
    derived: dict[str, torch.Tensor] = field(default_factory=dict)  # name -> [R, B, *shape], stored dtype


class ReplayBuffer:
    """The rings above, and one ring [R, C, *shape] per `DerivedField` of `derived`."""

    FIELDS = ("state", "action", "reward", "next_state", "terminated", "steps", "slot")  # what checkpoints hold
    # fields older files lack, and the value they meant: all 1-step (before n-step), slot 0 (before
    # the slot was stored: read by no learner of then)
    LEGACY = {"steps": 1.0, "slot": 0.0}

    def __init__(self, runs: int, capacity: int, state_dim: int, num_agents: int,
                 device: str | torch.device = "cpu", derived: Mapping[str, DerivedField] | None = None,
                 required: Iterable[str] = ()) -> None:
        """`required`: fields a loaded file must hold even where older files lack them (`LEGACY`)."""
        R, C, S, N = runs, capacity, state_dim, num_agents
        self.legacy = {k: v for k, v in self.LEGACY.items() if k not in set(required)}
        self.runs, self.capacity, self.state_dim, self.num_agents = R, C, S, N
        self.device = torch.device(device)
        self.shapes = {"state": (S,), "action": (N, 2), "reward": (N,), "next_state": (S,), "terminated": (),
                       "steps": (), "slot": ()}
        self.data = {k: torch.zeros((R, C) + shp, dtype=torch.float32, device=self.device)
                     for k, shp in self.shapes.items()}
        self.hooks = dict(derived or {})
        self.derived = {k: torch.zeros((R, C) + h.shape, dtype=h.dtype, device=self.device)
                        for k, h in self.hooks.items()}
        self.ptr = 0  # next write position
        self.size = 0  # filled positions
        self._out: dict[tuple[str, int, int, int], torch.Tensor] = {}

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes the preallocated rings hold: R * C * bytes_per_transition(...)."""
        return sum(v.numel() * v.element_size() for v in (*self.data.values(), *self.derived.values()))

    @staticmethod
    def bytes_per_transition(state_dim: int, num_agents: int,
                             derived: Mapping[str, DerivedField] | None = None) -> int:
        """Memory one transition of one run takes: the float32 fields and the derived ones."""
        S, N = state_dim, num_agents
        floats = 4 * (2 * S + 3 * N + 3)  # state, next_state, action (N, 2), reward (N), terminated, steps, slot
        return floats + sum(h.nbytes for h in (derived or {}).values())

    def add(self, state: np.ndarray | torch.Tensor, action: np.ndarray | torch.Tensor,
            reward: np.ndarray | torch.Tensor, next_state: np.ndarray | torch.Tensor,
            terminated: np.ndarray | torch.Tensor, steps: np.ndarray | torch.Tensor | None = None,
            slot: np.ndarray | torch.Tensor | None = None) -> None:
        """Store E transitions per run: state [R, E, S], action [R, E, N, 2], reward [R, E, N],
        next_state [R, E, S], terminated [R, E] (bool or float), steps [R, E] (default 1),
        slot [R, E] (state's episode slot; default 0)."""
        if steps is None:
            steps = np.ones(np.shape(terminated), dtype=np.float32)
        if slot is None:
            slot = np.zeros(np.shape(terminated), dtype=np.float32)
        values = dict(zip(self.FIELDS, (state, action, reward, next_state, terminated, steps, slot), strict=True))
        E = int(np.shape(terminated)[1]) if np.ndim(terminated) == 2 else -1
        if E < 1 or E > self.capacity:
            raise ValueError(f"terminated must have shape [R={self.runs}, E] with 1 <= E <= capacity, "
                             f"got {tuple(np.shape(terminated))}")
        pos = (self.ptr + torch.arange(E, device=self.device)) % self.capacity
        for k, v in values.items():
            want = (self.runs, E) + self.shapes[k]
            if tuple(np.shape(v)) != want:
                raise ValueError(f"{k} must have shape {list(want)}, got {list(np.shape(v))}")
            t = v if isinstance(v, torch.Tensor) else torch.from_numpy(np.array(v, dtype=np.float32))
            self.data[k].index_copy_(1, pos, t.to(device=self.device, dtype=torch.float32))
        for k, h in self.hooks.items():
            self.derived[k].index_copy_(1, pos, h.compute(self.data[h.source].index_select(1, pos)).to(h.dtype))
        self.ptr = (self.ptr + E) % self.capacity
        self.size = min(self.size + E, self.capacity)

    def sample_indices(self, keys: torch.Tensor, counter: int, batch_size: int) -> torch.Tensor:
        """[R, B] int64 positions in [0, size) for draw number `counter` (see module doc)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        j = counter * batch_size + torch.arange(batch_size, dtype=torch.int64, device=self.device)
        z = splitmix64(splitmix64(j)[None, :] ^ keys.to(self.device)[:, None])
        return (z & 0x7FFFFFFFFFFFFFFF) % self.size

    def sample(self, idx: torch.Tensor, first_run: int = 0) -> Batch:
        """Gather positions idx [R', B] of runs first_run .. first_run + R' - 1 (default: all R).

        The float fields go into batch tensors kept per (first_run, R', B) and reused by the
        next call for the same runs, so a Batch is valid until then (APF-MADDPG reads the
        round's last batch again after the step, and the prepared inputs can be views of it)."""
        R, B = idx.shape
        if not 0 <= first_run <= self.runs - R:
            raise ValueError(f"runs {first_run}..{first_run + R - 1} are not all among this buffer's {self.runs}")
        runs = torch.arange(first_run, first_run + R, device=self.device)
        flat = (idx + runs[:, None] * self.capacity).reshape(-1)
        out = {}
        for k, buf in self.data.items():
            shp = self.shapes[k]
            key = (k, first_run, R, B)
            o = self._out.get(key)
            if o is None:
                o = self._out[key] = torch.empty((R * B,) + shp, dtype=torch.float32, device=self.device)
            torch.index_select(buf.view((self.runs * self.capacity,) + shp), 0, flat, out=o)
            out[k] = o.view((R, B) + shp)
        derived = {k: buf.view((self.runs * self.capacity,) + self.hooks[k].shape).index_select(0, flat)
                   .view((R, B) + self.hooks[k].shape) for k, buf in self.derived.items()}
        return Batch(**out, derived=derived)

    def _recompute_derived(self, chunk: int = 1024) -> None:
        """The derived fields of the filled rows, from the stored ones (after a load).

        In chunks of `chunk` positions of all R runs: a hook's temporaries (the ego sort's are ~60 B
        per user and agent) stay ~10 MB per run at paper-45, so a resume stays inside its memory budget."""
        for k, h in self.hooks.items():
            for i in range(0, self.size, chunk):
                j = min(i + chunk, self.size)
                self.derived[k][:, i:j] = h.compute(self.data[h.source][:, i:j]).to(h.dtype)

    def state_dict(self, prefix: str = "buffer.") -> dict[str, torch.Tensor]:
        """The filled part of every field [R, size, ...] and the ring position.

        The fields are views into the live buffer, not copies: a checkpoint serialises them
        at once, and a copy of 10 runs' buffers doubled a compare worker's peak RSS (+800 MB,
        docs/performance.md). Serialise (or clone) before the next `add`.
        """
        d = {prefix + k: v[:, : self.size] for k, v in self.data.items()}
        d[prefix + "ptr"] = torch.tensor(self.ptr, dtype=torch.int64)
        d[prefix + "size"] = torch.tensor(self.size, dtype=torch.int64)
        return d

    def load_runs(self, ds: Iterable[Any], prefix: str = "buffer.") -> None:
        """Run i's rows from the i-th dict of `ds` (or anything with `[key]` and `pop(key, default)`:
        training reads each field from the run's file when it is asked for), each saved by a
        one-run buffer at the same ring position (the caller checks that).

        `ds` is iterated once, run by run, and each field is popped as it is copied, so a source
        that reads each field from its file when asked keeps one field of one run in memory
        besides these buffers (a 10-run resume once held all ten files at once: +490 MB).
        """
        for v in self.data.values():
            v.zero_()
        for i, d in enumerate(ds):
            size, ptr = int(d[prefix + "size"]), int(d[prefix + "ptr"])
            for k, v in self.data.items():
                src = d.pop(prefix + k, None)
                if src is None and k in self.legacy:  # a file from before the field existed
                    v[i, :size] = self.legacy[k]
                    continue
                if src is None:
                    raise KeyError(prefix + k)
                v[i, :size] = src[0].to(self.device)
            self.ptr, self.size = ptr, size
        self._recompute_derived()

    def load_state_dict(self, d: dict[str, torch.Tensor], prefix: str = "buffer.") -> None:
        size = int(d[prefix + "size"])
        for k, v in self.data.items():
            v.zero_()
            if prefix + k not in d and k in self.legacy:  # a file from before the field existed
                v[:, :size] = self.legacy[k]
                continue
            v[:, :size] = d[prefix + k].to(self.device)
        self.ptr, self.size = int(d[prefix + "ptr"]), size
        self._recompute_derived()
