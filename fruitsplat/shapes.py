"""Unit fruit shapes shared by the scene generator and the counter's templates (semi-axes 1, long axis z)."""

from __future__ import annotations

import numpy as np

PEAR_NECK_START = -0.1  # the neck narrows from this height (in semi-axes) to the top
PEAR_NECK_NARROWING = 0.45  # the top is this much narrower than a sphere


def pear_width(z: np.ndarray) -> np.ndarray:
    """Relative width of a pear at height z in [-1, 1]: 1 below the neck, smoothly narrower above."""
    t = np.clip((np.asarray(z) - PEAR_NECK_START) / (1.0 - PEAR_NECK_START), 0, 1)
    return 1.0 - PEAR_NECK_NARROWING * t * t * (3 - 2 * t)


def implicit(shape: str, points: np.ndarray) -> np.ndarray:
    """(M, 3) points in unit-shape coordinates -> (M,) value < 0 inside, 0 on the surface, ~distance nearby."""
    if shape in ("sphere", "ellipsoid"):
        return np.linalg.norm(points, axis=1) - 1.0
    if shape == "pear":
        z = points[:, 2]
        rho = np.hypot(points[:, 0], points[:, 1])
        inside_z = np.abs(z) <= 1
        surface_rho = np.sqrt(np.clip(1 - z * z, 0, None)) * pear_width(z)
        return np.where(inside_z, rho - surface_rho, np.abs(z) - 1 + rho)
    raise ValueError(f"fruit shape must be sphere, ellipsoid or pear, got {shape!r}")
