"""Ground-truth fruit -> FruitClouds that look like an exporter's: grid points on (parts of) fruit surfaces.

Used to test and benchmark the counter on its own. Points lie on one global lattice of the voxel size,
like the exporter's grid, within half a voxel of each fruit's surface (or inside it, for solid fill).
"""

from __future__ import annotations

import numpy as np

from fruitsplat.deps import open3d as _open3d
from fruitsplat.cloud import Fill, FruitCloud
from fruitsplat.shapes import implicit


def fruit_points(centre: np.ndarray, semi: np.ndarray, rotation: np.ndarray, shape: str, voxel: float,
                 solid: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Lattice points of one fruit: points (P, 3) and outward unit directions from the centre (P, 3)."""
    bound = semi.max() + voxel
    lo = np.floor((centre - bound) / voxel).astype(np.int64)
    hi = np.ceil((centre + bound) / voxel).astype(np.int64)
    axes = [np.arange(a, b + 1) * voxel for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    local = (grid - centre) @ rotation  # into the fruit's frame
    value = implicit(shape, local / semi) * semi.min()
    keep = value <= 0 if solid else np.abs(value) <= 0.5 * voxel
    pts = grid[keep]
    dirs = pts - centre
    return pts, dirs / (np.linalg.norm(dirs, axis=1, keepdims=True) + 1e-12)


def cloud_from_fruit(centres: np.ndarray, semi_axes: np.ndarray, voxel: float, shape: str = "sphere",
                     rotations: np.ndarray | None = None, view_dirs: np.ndarray | None = None,
                     cap_cos: float = 0.0, solid: bool = False) -> FruitCloud:
    """Cloud of K fruit. With `view_dirs` (K, 3) only the cap facing that direction is kept
    (points whose outward direction has cosine > cap_cos with it): what one side of the tree sees."""
    rotations = np.broadcast_to(np.eye(3), (len(centres), 3, 3)) if rotations is None else rotations
    parts = []
    for k in range(len(centres)):
        pts, dirs = fruit_points(centres[k], semi_axes[k], rotations[k], shape, voxel, solid)
        if view_dirs is not None:
            pts = pts[dirs @ view_dirs[k] > cap_cos]
        parts.append(pts)
    pts = np.unique(np.concatenate(parts), axis=0) if parts else np.empty((0, 3))
    return FruitCloud(pts, np.tile(np.float32([0.8, 0.1, 0.1]), (len(pts), 1)), np.ones(len(pts), np.float32), voxel,
                      Fill.solid if solid else Fill.surface)


def with_points(cloud: FruitCloud, extra: np.ndarray) -> FruitCloud:
    pts = np.concatenate([cloud.points, extra])
    return FruitCloud(pts, np.concatenate([cloud.colors, np.full((len(extra), 3), 0.5, np.float32)]),
                      np.ones(len(pts), np.float32), cloud.voxel_size, cloud.fill)


def uniform_outliers(cloud: FruitCloud, fraction: float, rng: np.random.Generator) -> FruitCloud:
    """Add `fraction` × len(cloud) points uniformly in the cloud's bounding box."""
    lo, hi = cloud.points.min(0), cloud.points.max(0)
    return with_points(cloud, rng.uniform(lo, hi, (int(fraction * len(cloud)), 3)))


def visible_caps(centres: np.ndarray, semi_axes: np.ndarray, rotations: np.ndarray, shape: str, voxel: float,
                 raycaster, camera_centres: np.ndarray, tolerance: float) -> tuple[FruitCloud, np.ndarray]:
    """Lattice points on each fruit surface that at least one camera sees unoccluded (open3d RaycastingScene).

    Returns the cloud and, per fruit, the fraction of its surface points that are seen (K,)."""
    o3d = _open3d()

    parts = [fruit_points(centres[k], semi_axes[k], rotations[k], shape, voxel)[0] for k in range(len(centres))]
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    pts = np.concatenate(parts) if parts else np.empty((0, 3))
    seen = np.zeros(len(pts), bool)
    for cam in camera_centres:
        todo = np.flatnonzero(~seen)
        d = pts[todo] - cam
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(cam, d.shape), d / dist[:, None]]).astype(np.float32)
        t = raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen[todo[t >= dist - tolerance]] = True
    fraction = np.bincount(owner[seen], minlength=len(parts)) / np.maximum(np.bincount(owner, minlength=len(parts)), 1)
    kept = np.unique(pts[seen], axis=0)
    cloud = FruitCloud(kept, np.tile(np.float32([0.8, 0.1, 0.1]), (len(kept), 1)), np.ones(len(kept), np.float32), voxel)
    return cloud, fraction
