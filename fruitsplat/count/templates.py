"""Fruit templates: FruitConfig + voxel size -> template points (T, 3) centred at the origin, sampled like the exporter.

The exporter keeps grid points, so templates are grid points too: those inside the shape (solid) or
within half a voxel of its surface (surface).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fruitsplat.cloud import Fill
from fruitsplat.count.config import FruitConfig
from fruitsplat.deps import open3d as _open3d
from fruitsplat.shapes import implicit


@dataclass
class Template:
    points: np.ndarray  # (T, 3) world units, centred at the origin, long axis along z
    radius: float  # long semi-axis
    semi_axes: np.ndarray  # (3,) bounding semi-axes
    fill: Fill = Fill.surface  # a shell or a solid

    @property
    def mean_radius(self) -> float:
        """Radius of the sphere of equal volume: a rotation-free stand-in for the shape."""
        return float(np.cbrt(np.prod(self.semi_axes)))

    @property
    def silhouette_area(self) -> float:
        """World units²: the largest silhouette the shape casts, its ellipse across the two longest semi-axes."""
        long, mid = np.sort(self.semi_axes)[::-1][:2]
        return float(np.pi * long * mid)


def _grid_points(extent: np.ndarray, voxel: float) -> np.ndarray:
    axes = [np.arange(-e - voxel, e + voxel + 1e-12, voxel) for e in extent]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def make_template(fruit: FruitConfig, radius: float, voxel: float, fill: Fill) -> Template:
    """Template of the fruit at `radius`, sampled on a grid of `voxel` like the exporter, as a shell or a
    solid (`fill`, as the counter read the cloud: count.cascade.cloud_fill)."""
    if fruit.template_ply:
        return _template_from_ply(fruit, radius, voxel, fill)
    semi = radius * np.asarray(fruit.axes, dtype=np.float64)
    grid = _grid_points(semi, voxel)
    # distance to the surface measured along the gradient is approximated by scaling with the semi-axis
    value = implicit(fruit.shape, grid / semi) * semi.min()
    keep = value <= 0 if fill == Fill.solid else np.abs(value) <= 0.5 * voxel
    return Template(grid[keep], radius, semi, fill)


def _template_from_ply(fruit: FruitConfig, radius: float, voxel: float, fill: Fill) -> Template:
    o3d = _open3d()

    mesh = o3d.io.read_triangle_mesh(fruit.template_ply)
    if len(mesh.triangles) == 0:
        pcd = o3d.io.read_point_cloud(fruit.template_ply)
        pts = np.asarray(pcd.points)
        if len(pts) == 0:
            raise ValueError(f"fruit.template_ply={fruit.template_ply}: no triangles or points")
    else:
        pts = np.asarray(mesh.sample_points_uniformly(20000).points)
    pts = pts - pts.mean(0)
    long = np.abs(pts).max(0).max()
    pts = pts * radius / long
    semi = np.abs(pts).max(0)
    # snap to the grid so the template's density matches the exporter's
    snapped = np.unique(np.round(pts / voxel), axis=0) * voxel
    if fill == Fill.solid:  # fruit are convex enough that the scan's hull is its solid
        from scipy.spatial import Delaunay

        grid = _grid_points(semi, voxel)
        snapped = np.unique(np.concatenate([snapped, grid[Delaunay(snapped).find_simplex(grid) >= 0]]), axis=0)
    return Template(snapped, radius, semi, fill)
