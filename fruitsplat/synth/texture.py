"""World-space procedural texture: (M, D) surface points (D = 2 or 3) -> (M, 3) smooth colour noise in [0, 1]."""

from __future__ import annotations

import numpy as np

TABLE_SIDE = {2: 1024, 3: 64}  # lattice table size per dimension; the noise repeats every side * cell


class ValueNoise:
    """Fractal value noise: smoothstep-interpolated random lattice colours, summed over cell sizes.

    The random lattice is a precomputed, seeded table indexed modulo its side, so a lookup is a
    gather instead of a hash: cheap enough for a million shading points per view."""

    def __init__(self, dims: int, cells: tuple[float, ...], weights: tuple[float, ...], seed: int = 0):
        side = TABLE_SIDE[dims]
        rng = np.random.default_rng(seed)
        self.dims, self.side, self.cells, self.weights = dims, side, cells, weights
        self.tables = [rng.random((side,) * dims + (3,), dtype=np.float32) for _ in cells]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)[:, : self.dims]
        out = np.zeros((len(points), 3), np.float32)
        strides = self.side ** np.arange(self.dims - 1, -1, -1)  # row-major strides of the table
        for table, cell, weight in zip(self.tables, self.cells, self.weights):
            flat_table = table.reshape(-1, 3)
            q = points / cell
            base = np.floor(q).astype(np.int64)
            f = (q - base).astype(np.float32)
            f = f * f * (3 - 2 * f)  # smoothstep: no creases at cell borders
            lo = (base % self.side) * strides  # per-dimension offsets of the two lattice neighbours
            hi = ((base + 1) % self.side) * strides
            for corner in np.ndindex(*(2,) * self.dims):
                w = np.ones(len(points), np.float32)
                idx = np.zeros(len(points), np.int64)
                for d, c in enumerate(corner):
                    w *= f[:, d] if c else 1 - f[:, d]
                    idx += hi[:, d] if c else lo[:, d]
                out += (weight * w)[:, None] * np.take(flat_table, idx, axis=0)
        return out
