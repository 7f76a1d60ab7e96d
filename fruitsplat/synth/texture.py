"""World-space procedural texture: (M, D) surface points (D = 2 or 3) -> (M, 3) smooth colour noise in [0, 1]."""

from __future__ import annotations

import numpy as np

# Large odd constants of a spatial hash (Teschner et al. 2003) and of a colour scrambler.
_HASH = np.array([73856093, 19349663, 83492791], dtype=np.int64)
_SCRAMBLE = np.array([2654435761, 40503, 1013904223], dtype=np.int64)


def _lattice(idx: np.ndarray, seed: int) -> np.ndarray:
    h = np.full(len(idx), seed, dtype=np.int64)
    for axis in range(idx.shape[1]):
        h ^= idx[:, axis] * _HASH[axis]
    return (h[:, None] * _SCRAMBLE) % 1000 / 1000.0


def value_noise(points: np.ndarray, cell: float, seed: int = 0) -> np.ndarray:
    """Smoothstep-interpolated hashed lattice colours on a grid of `cell` metres (2D for planes, 3D else)."""
    q = np.asarray(points, dtype=np.float64) / cell
    base = np.floor(q).astype(np.int64)
    f = q - base
    f = f * f * (3 - 2 * f)  # smoothstep: no creases at cell borders
    out = np.zeros((len(q), 3))
    for corner in np.ndindex(*(2,) * q.shape[1]):
        c = np.asarray(corner)
        w = np.prod(np.where(c, f, 1 - f), axis=1)
        out += w[:, None] * _lattice(base + c, seed)
    return out


def fractal_noise(points: np.ndarray, cells: tuple[float, ...], weights: tuple[float, ...], seed: int = 0) -> np.ndarray:
    """Weighted sum of value noise at several cell sizes (weights should sum to 1)."""
    out = np.zeros((len(points), 3))
    for k, (cell, weight) in enumerate(zip(cells, weights)):
        out += weight * value_noise(points, cell, seed + k)
    return out
