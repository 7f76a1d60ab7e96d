"""Fruit masks + depth maps + focal lengths -> the fruit radius in world units, with no user input.

A fruit of long semi-axis r at depth z spans r·f/z pixels. Each mask blob (a connected fruit region)
gives its long semi-axis in pixels from its area and second moments (for an ellipse of semi-axes a ≥ b:
area = πab and the moments' eigenvalue ratio is a²/b²), the depth maps give z at its pixels, so every
blob is one measurement of r, and blobs cut by the image border are dropped. Leaves cut slivers off many fruit
(smaller blobs) and touching fruit merge (larger ones); whole fruit, the most common blob, form the peak. The
estimate is that peak: the mode of a kernel density of log r, each blob weighted by its diameter in pixels
(√area), so whole fruit outweigh slivers while a few large merged blobs cannot take over. A median is not
scale-free: slivers multiply with the resolution (more clear any pixel floor) and dragged it from 0.91× to
0.51× of a lemon's radius between 256 and 768 px; the weighted mode reads 0.93×–1.11× on four presets at
256–768 px (`experiments/results/size.md`). An elongated fruit seen from a random direction shows less than
its long semi-axis, so the mode is divided by `shape_factor`, the median projected long semi-axis of its shape.
Below ~2 px of radius the blobs are too coarse and dense fruit merge often: the estimate reads high, which
the pipeline's cross-check against the exported cloud reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fruitsplat.domains import at_least, knob

MIN_AREA_PX = 6  # smaller blobs are too coarse to measure
MAX_BLOBS_PER_VIEW = 400  # the largest blobs of a view are measured: plenty for a median, bounded time
# the density of log r is smoothed over 6 % of the radius: 4–8 % all read within 3 % of it (experiments/results/size.md)
BANDWIDTH = 0.06
PIXEL_VARIANCE = 1.0 / 12.0  # variance a hard-edged pixel grid adds along each axis of a blob's moments


@dataclass
class SizeOptions:
    """Mirrors `fruit.estimate` (conf/fruit/*.yaml): how the radius is read from masks and depths."""

    views: int = knob(12, at_least(1))  # views measured, evenly spread over the capture


@dataclass
class FruitSize:
    """The fruit radius a run works with, in the working frame's units, and where it came from."""

    radius: float
    source: str  # "fruit.radius" | "dataset" | "masks+depth"
    blobs: int = 0  # blobs measured (masks+depth)
    spread: float | None = None  # (q90 - q10) / median of the per-blob radii
    cloud_radius: float | None = None  # the counter's own reading of the exported cloud, for the cross-check
    metres_per_unit: float | None = None  # with fruit.size_m: the scale that makes outputs metric

    def summary(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def blob_semi_axes(mask: np.ndarray, min_area: int, max_blobs: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """(H, W) mask in [0, 1] -> long semi-axes in pixels (B,) of its blobs not touching the border, and each
    blob's pixel indices into the flattened image."""
    binary = (mask > 0.5).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    h, w = mask.shape
    semi, pixels = [], []
    flat = labels.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(n + 1))
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if area < min_area or x == 0 or y == 0 or x + bw == w or y + bh == h:
            continue
        idx = order[bounds[k] : bounds[k + 1]]
        v, u = np.divmod(idx, w)
        cov = np.cov(np.stack([u, v]).astype(np.float64))
        lam = np.clip(np.linalg.eigvalsh(cov) - PIXEL_VARIANCE, 1e-6, None)
        elongation = np.sqrt(lam[1] / lam[0])
        semi.append(np.sqrt(area / np.pi * elongation))
        pixels.append(idx)
        if len(semi) >= max_blobs:
            break
    return np.asarray(semi), pixels


def radius_from_masks(masks: np.ndarray, depths: np.ndarray, focal: np.ndarray, axes=(1.0, 1.0, 1.0),
                      opts: SizeOptions | None = None) -> tuple[float, int, float]:
    """masks (N, H, W) in [0, 1], depths (N, H, W) along the optical axis (world units, 0: unknown), focal (N,)
    pixels, the fruit's relative semi-axes -> (long semi-axis in world units, blobs measured, spread of the
    per-blob radii)."""
    opts = opts or SizeOptions()
    radii, areas = [], []
    for mask, depth, f in zip(masks, depths, focal):
        semi, pixels = blob_semi_axes(mask, MIN_AREA_PX, MAX_BLOBS_PER_VIEW)
        flat = depth.ravel()
        for a, idx in zip(semi, pixels):
            z = flat[idx]
            z = z[np.isfinite(z) & (z > 0)]
            if len(z):
                radii.append(a * float(np.median(z)) / float(f))
                areas.append(len(idx))
    if len(radii) < 5:
        raise ValueError(f"only {len(radii)} whole fruit blobs of at least {MIN_AREA_PX} px in the masks; "
                         "too few to measure the fruit size (set fruit.radius or fruit.size_m)")
    radii = np.asarray(radii)
    peak = log_mode(radii, np.sqrt(np.asarray(areas, dtype=np.float64)), BANDWIDTH)
    q10, q50, q90 = np.quantile(radii, [0.1, 0.5, 0.9])
    return peak / shape_factor(axes), len(radii), float((q90 - q10) / q50)


def log_mode(values: np.ndarray, weights: np.ndarray, bandwidth: float, grid: int = 512) -> float:
    """The peak of a weighted Gaussian kernel density of log(values) (values > 0, bandwidth in log units)."""
    x = np.log(values)
    at = np.linspace(x.min() - bandwidth, x.max() + bandwidth, grid)
    density = (np.exp(-0.5 * ((at[:, None] - x[None, :]) / bandwidth) ** 2) * weights[None, :]).sum(1)
    return float(np.exp(at[np.argmax(density)]))


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The value below which half of the total weight lies."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, cumulative[-1] / 2)])


def shape_factor(axes, samples: int = 4096, seed: int = 0) -> float:
    """Median long semi-axis of the silhouette of a fruit with semi-axes `axes` (long one 1) over uniformly
    random orientations: the singular values of the first two rows of R·diag(axes) are the silhouette's."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.random(samples, random_state=seed).as_matrix()  # (S, 3, 3)
    a = np.asarray(axes, dtype=np.float64) / max(axes)
    return float(np.median(np.linalg.svd(rot[:, :2, :] * a[None, None, :], compute_uv=False)[:, 0]))


def measured_views(n: int, views: int) -> np.ndarray:
    """Indices of up to `views` views spread evenly over n."""
    return np.unique(np.linspace(0, n - 1, min(views, n)).round().astype(int))
