"""Counter-based random numbers: the draws of an episode depend on (split, seed, episode, draw) only.

This is what makes evaluation episodes paired across arms (every controller sees the same forests and
targets for the same ``(seed, episode)``, whatever the batch size or device) and keeps the evaluation
split disjoint from the training split: the split is hashed into every key. All arithmetic stays in
non-negative int64 below 2**32, so the numbers are the same on every device.
"""

from __future__ import annotations

import torch

_MASK32 = 0xFFFFFFFF
SPLIT_IDS = {"train": 0x5EED7121, "eval": 0xE7A1F00D}


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer mixer (lowbias32), elementwise on an int64 tensor of values in [0, 2**32)."""
    x = x & _MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK32
    return x ^ (x >> 16)


def episode_keys(split: str, seed: int, episodes: torch.Tensor) -> torch.Tensor:
    """One key per episode index, shape like ``episodes`` (int64)."""
    base = hash32(torch.tensor(SPLIT_IDS[split] ^ (seed & _MASK32), dtype=torch.int64, device=episodes.device))
    return hash32(base ^ hash32(episodes.to(torch.int64) & _MASK32))


def uniform(keys: torch.Tensor, count: int, offset: int = 0) -> torch.Tensor:
    """Uniform floats in [0, 1), shape (*keys.shape, count): draw ``offset + j`` of each key, float32."""
    draw = torch.arange(offset, offset + count, dtype=torch.int64, device=keys.device)
    bits = hash32(keys.unsqueeze(-1) ^ hash32(draw * 0x9E3779B1 + 0x632BE5AB))
    return (bits >> 8).to(torch.float32) * (1.0 / (1 << 24))


def uniform_range(keys: torch.Tensor, count: int, low: float, high: float, offset: int = 0) -> torch.Tensor:
    """Uniform floats in [low, high), shape (*keys.shape, count)."""
    return low + (high - low) * uniform(keys, count, offset)
