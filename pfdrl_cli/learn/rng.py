"""numpy Generator state <-> uint8 tensor, so a training loop's RNG fits in a safetensors file."""

from __future__ import annotations

import json

import numpy as np
import torch


def generator_to_tensor(rng: np.random.Generator) -> torch.Tensor:
    """The bit generator's full state as a uint8 tensor (JSON bytes; ints of any size kept exact)."""
    raw = json.dumps(rng.bit_generator.state).encode()
    return torch.frombuffer(bytearray(raw), dtype=torch.uint8).clone()


def generator_from_tensor(t: torch.Tensor) -> np.random.Generator:
    """Inverse of `generator_to_tensor`: a Generator continuing the saved stream exactly."""
    state = json.loads(t.numpy().tobytes().decode())
    bit_gen = getattr(np.random, state["bit_generator"])()
    bit_gen.state = state
    return np.random.Generator(bit_gen)
