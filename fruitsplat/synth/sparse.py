"""Rendered depth maps + cameras -> a simulated SfM point cloud: surface points seen in several views, jittered.

Real captures reach fruitsplat with COLMAP's sparse points (nerfstudio's `sparse_pc.ply`); the synthetic
scenes ship the same kind of cloud so a backend that starts from SfM points is exercised on them too.
Points are back-projected from random pixels, kept only where at least `min_views` depth maps agree that
the point is visible (what triangulation needs), and moved by `noise_px` pixels of reprojection error.
"""

from __future__ import annotations

import numpy as np

from fruitsplat.capture import Cameras


def simulated_sfm(cameras: Cameras, depths: np.ndarray, n_points: int, noise_px: float, min_views: int,
                  depth_tolerance: float, rng: np.random.Generator) -> np.ndarray:
    """depths (N, H, W) metres along the optical axis (0: sky) -> up to n_points points (P, 3)."""
    n, h, w = depths.shape
    candidates = []
    per_view = max(1, 2 * n_points // n)  # oversampled: some candidates fail the visibility test
    for i in range(n):
        v, u = rng.integers(0, h, per_view), rng.integers(0, w, per_view)
        z = depths[i, v, u]
        ok = z > 0
        origins, dirs = cameras.rays_at(i, u[ok] + 0.5, v[ok] + 0.5)
        along = dirs @ cameras.forward[i]
        candidates.append(origins + dirs * (z[ok] / along)[:, None])
    points = np.concatenate(candidates)
    points = points[views_seeing(cameras, depths, points, depth_tolerance) >= min_views]
    points = points[rng.permutation(len(points))[:n_points]]
    if len(points) == 0:
        return points
    # reprojection error of noise_px pixels at each point's distance from the nearest camera
    dist = np.linalg.norm(points[:, None, :] - cameras.centres[None], axis=-1).min(1)
    return points + rng.normal(size=points.shape) * (noise_px * dist / float(np.mean(cameras.fx)))[:, None]


def views_seeing(cameras: Cameras, depths: np.ndarray, points: np.ndarray, depth_tolerance: float) -> np.ndarray:
    """(P,) in how many views each point (P, 3) is visible: inside the image and at the depth (N, H, W, at the
    cameras' image size) that view saw there, within `depth_tolerance` of the depth (relative)."""
    seen = np.zeros(len(points), np.int64)
    for j in range(len(depths)):
        u, v, inside, z = cameras.pixels(j, points)
        d = np.zeros(len(points))
        d[inside] = depths[j, v[inside], u[inside]]
        seen += inside & (np.abs(d - z) <= depth_tolerance * np.maximum(z, 1e-9))
    return seen
