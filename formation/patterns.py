"""Formation patterns: each UAV's offset from the formation centre (SPEC 1), for any number of UAVs."""

from __future__ import annotations

import math

import numpy as np

from formation.config import PATTERNS, ConfigError


def _grid(num_uavs: int, spacing: float, axes: tuple[int, int]) -> np.ndarray:
    cols = math.ceil(math.sqrt(num_uavs))
    index = np.arange(num_uavs)
    offsets = np.zeros((num_uavs, 3))
    # row 0 on top (z) or in front (x); columns run from +y (left) to -y
    offsets[:, 1] = -(index % cols) * spacing
    offsets[:, axes[1]] = -(index // cols) * spacing
    return offsets


def _v(num_uavs: int, spacing: float) -> np.ndarray:
    half_angle = math.radians(45.0)
    offsets = np.zeros((num_uavs, 3))
    for i in range(1, num_uavs):
        arm = (i + 1) // 2
        side = 1.0 if i % 2 else -1.0
        offsets[i] = (-arm * spacing * math.cos(half_angle), side * arm * spacing * math.sin(half_angle), 0.0)
    return offsets


def _line(num_uavs: int, spacing: float) -> np.ndarray:
    offsets = np.zeros((num_uavs, 3))
    offsets[:, 1] = -np.arange(num_uavs) * spacing
    return offsets


def formation_offsets(pattern: str, num_uavs: int, spacing: float) -> np.ndarray:
    """Offsets of each UAV from the formation centre, shape (num_uavs, 3), m, centred on their mean.

    ``grid3x3_yz`` is a wall in the y-z plane facing the flight direction (x); ``grid3x3_xy`` the same grid
    lying horizontally; both take ceil(sqrt(N)) columns for any N. ``v`` is a V with its apex ahead,
    ``line`` a line abreast along y.
    """
    if pattern == "grid3x3_yz":
        offsets = _grid(num_uavs, spacing, (1, 2))
    elif pattern == "grid3x3_xy":
        offsets = _grid(num_uavs, spacing, (1, 0))
    elif pattern == "v":
        offsets = _v(num_uavs, spacing)
    elif pattern == "line":
        offsets = _line(num_uavs, spacing)
    else:
        raise ConfigError("env.pattern", f"unknown value {pattern!r}; choose one of {', '.join(PATTERNS)}")
    return offsets - offsets.mean(axis=0, keepdims=True)


def centre_uav(offsets: np.ndarray) -> int:
    """Index of the UAV closest to the formation centre (the first to learn in the default chain order)."""
    return int(np.argmin(np.linalg.norm(offsets, axis=1)))
