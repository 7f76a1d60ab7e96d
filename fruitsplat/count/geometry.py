"""Point groups of a fruit cloud -> the measures the counter reads: volume, extent, a fruit's centre, and the robust
Hausdorff distance between a group and its fruit template's cap (all in world units)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from fruitsplat.cloud import Fill
from fruitsplat.count.config import FruitConfig, VolumeMeasure
from fruitsplat.count.templates import Template
from fruitsplat.deps import open3d as _open3d

HAUSDORFF_PERCENTILE = 95.0  # robust Hausdorff: this percentile of the distances, so stray points do not decide k
HAUSDORFF_SAMPLE = 4000  # query points per direction of the robust Hausdorff distance
# the fixed-radius sphere refit (a cap too flat or noisy for the algebraic fit) runs on at most this many of the
# points, since its centre's error from the subsample (~noise / sqrt(2000)) is far below a voxel, and stops once a
# step is below this share of the radius (~1/100 voxel at 8 voxels per radius)
SPHERE_REFIT_SAMPLE = 2000
SPHERE_REFIT_TOLERANCE = 1e-3
NORMAL_EQUATIONS_MIN_EIG = 1e-8  # smallest / largest eigenvalue of aᵀa the normal equations are trusted with


def volume_of(points: np.ndarray, measure: VolumeMeasure, voxel: float) -> float:
    """Volume of a point set: occupied voxels of edge `voxel`, or the convex hull."""
    if len(points) == 0:
        return 0.0
    if measure == VolumeMeasure.hull:
        try:
            return float(ConvexHull(points).volume)
        except (QhullError, ValueError):
            return 0.0
    return float(len(np.unique(np.floor(points / voxel).astype(np.int64), axis=0))) * voxel**3


def principal_extent(points: np.ndarray) -> float:
    """Robust length (2nd to 98th percentile) of the point set along its main axis."""
    if len(points) < 3:
        return 0.0
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt[0]
    lo, hi = np.percentile(along, [2, 98])
    return float(hi - lo)


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (M,) of points (M, 3), -1 for noise; min_samples counts the point itself. open3d's, which
    gives scikit-learn's partition about 4x faster on a million points."""
    o3d = _open3d()

    if len(points) == 0:
        return np.zeros(0, int)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    return np.asarray(cloud.cluster_dbscan(eps, min_samples, print_progress=False), dtype=int)


def _least_squares(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin |a x - b| for a tall a (n, k) of small k: the normal equations, far cheaper than an SVD of a. They
    square a's condition number, so a nearly degenerate a (points on a line or a tiny cap) goes to lstsq."""
    ata = a.T @ a
    eig = np.linalg.eigvalsh(ata)
    if eig[0] > NORMAL_EQUATIONS_MIN_EIG * eig[-1]:
        return np.linalg.solve(ata, a.T @ b)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def fit_sphere_centre(points: np.ndarray, r_lo: float, r_hi: float) -> np.ndarray:
    """Centre of the sphere that best fits the points, with its radius kept in [r_lo, r_hi].

    An algebraic fit gives the centre of curvature even for a cap; where its radius leaves the
    allowed range (a flat or noisy cap), the centre is refitted with the radius clamped.
    """
    centroid = points.mean(0)
    if len(points) < 4:
        return centroid
    local = points - centroid  # centred coordinates keep the linear system well conditioned at any scale
    a = np.column_stack([2 * local, np.ones(len(points))])
    b = (local**2).sum(1)
    sol = _least_squares(a, b)
    r2 = sol[3] + sol[:3] @ sol[:3]
    centre = sol[:3] + centroid
    r = math.sqrt(r2) if r2 > 0 else 0.0
    if r_lo <= r <= r_hi and np.linalg.norm(centre - centroid) <= r_hi:
        return centre
    r_fix = float(np.clip(r, r_lo, r_hi))
    if len(points) > SPHERE_REFIT_SAMPLE:
        points = points[np.random.default_rng(0).choice(len(points), SPHERE_REFIT_SAMPLE, replace=False)]
    # start inside the fruit: from the centroid, away from the points' best plane, toward the algebraic centre
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2]
    if np.dot(centre - centroid, normal) < 0:
        normal = -normal
    c = centroid + normal * 0.5 * r_fix
    for _ in range(15):  # Gauss-Newton on sum (|p - c| - r)^2
        d = points - c
        dist = np.linalg.norm(d, axis=1) + 1e-12
        jac = -d / dist[:, None]
        res = dist - r_fix
        step = _least_squares(jac, -res)
        c = c + step
        if np.linalg.norm(step) < SPHERE_REFIT_TOLERANCE * r_fix:
            break
    return c


def fruit_centre(points: np.ndarray, fill: Fill, r_lo: float, r_hi: float) -> np.ndarray:
    """Where a group of points puts its fruit's centre: a sphere fit for a shell (a cap's centroid lies near the
    surface), the centroid for a solid (a sphere fit to a filled, fuzzy group wanders, and pulls the centres of
    touching fruit together)."""
    return fit_sphere_centre(points, r_lo, r_hi) if fill == Fill.surface else points.mean(0)


def cap_template(template_pts: np.ndarray, centre: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The part of the template (moved to `centre`) that faces the way `group`'s points face from there."""
    rel = group - centre
    dirs = rel / (np.linalg.norm(rel, axis=1, keepdims=True) + 1e-12)
    mean_dir = dirs.mean(0)
    if np.linalg.norm(mean_dir) < 1e-6:
        return template_pts + centre
    mean_dir /= np.linalg.norm(mean_dir)
    cos_cap = np.percentile(dirs @ mean_dir, 2)  # the cap covers 98% of the points' directions
    t_dirs = template_pts / (np.linalg.norm(template_pts, axis=1, keepdims=True) + 1e-12)
    keep = t_dirs @ mean_dir >= cos_cap
    return template_pts[keep] + centre if keep.any() else template_pts + centre


def hausdorff(a: np.ndarray, b: np.ndarray, percentile: float) -> float:
    """Robust symmetric Hausdorff: the larger of the two directed distances' percentiles.

    Percentiles of a random subsample of the query side are as good as of all points, and cheaper."""
    rng = np.random.default_rng(0)
    a_q = a if len(a) <= HAUSDORFF_SAMPLE else a[rng.choice(len(a), HAUSDORFF_SAMPLE, replace=False)]
    b_q = b if len(b) <= HAUSDORFF_SAMPLE else b[rng.choice(len(b), HAUSDORFF_SAMPLE, replace=False)]
    d_ab = cKDTree(b).query(a_q)[0]
    d_ba = cKDTree(a).query(b_q)[0]
    return float(max(np.percentile(d_ab, percentile), np.percentile(d_ba, percentile)))


def radius_bounds(template: Template, fruit: FruitConfig) -> tuple[float, float]:
    """Range of radii a sphere fit to one fruit of this template may take, given the size spread."""
    return template.semi_axes.min() * (1 - fruit.size_spread), template.semi_axes.max() * (1 + fruit.size_spread)


def single_score(points: np.ndarray, template: Template, fruit: FruitConfig) -> float:
    """Robust Hausdorff distance (world units) between one fruit's points (M, 3) and its template's cap."""
    r_lo, r_hi = radius_bounds(template, fruit)
    centre = fruit_centre(points, template.fill, r_lo, r_hi)
    return hausdorff(points, cap_template(template.points, centre, points), HAUSDORFF_PERCENTILE)


def voxel_downsample(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the mean) per occupied voxel: points (P, 3) and, per input point, its output index (M,)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse = np.unique(flat, return_inverse=True)
    counts = np.bincount(inverse)
    means = np.stack([np.bincount(inverse, weights=points[:, d]) for d in range(3)], 1) / counts[:, None]
    return means, inverse
