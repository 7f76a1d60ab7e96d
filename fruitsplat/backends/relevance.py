"""Fruit masks (N, H, W) -> the pixels near fruit (N, H, W) bool, where the fits spend part of their rays and crops.

A view is mostly leaves, sky and ground; a uniform sampler spends a fruit's share of the image on it, which
for a plum at 256² is a few rays a step. Sampling a share of the rays (NeRF) or crops (splat) from the
fruit, its borders and what lies in front of it (the mask dilated by about a fruit's own radius in pixels,
measured from the masks) spends the budget where the count is decided; the uniform rest keeps the scene
around it consistent, so no floaters appear there to be mistaken for fruit.

Masks and cameras -> for points in space, the share of the views that see fruit there (`fruit_view_share`),
where the NeRF's density starts solid and the splat's Gaussians start, besides the SfM points.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from fruitsplat.capture import ROI, Cameras

MIN_BLOB_PIXELS = 4  # smaller mask blobs are slivers of occluded fruit: they say nothing about a fruit's size
# Most blobs are fruit cut by leaves: their median is half a whole fruit's radius on the dense trees (paper capture:
# mango 2.3 px against 4.6-5.1, apple 2.5 against 5.7-6.3), their 90th percentile 10-40 % above it (plum 60-80 %:
# touching plums make one blob). A grid step a little over a fruit's radius still puts a point in most fruit.
WHOLE_FRUIT_QUANTILE = 0.9
SEED_GRID_MAX = 8_000_000  # grid points the seed vote may test (~3 s a million over 100 views): a coarser grid beyond


def fruit_pixel_radius(masks: np.ndarray, quantile: float = 0.5) -> float | None:
    """The `quantile` of the radii in pixels (sqrt(area / π)) of the fruit blobs of the masks (N, H, W) in [0, 1]
    (soft masks counted by area); None when no blob is large enough to measure."""
    radii = []
    for mask in masks:
        n, labels, stats, _ = cv2.connectedComponentsWithStats((mask >= 0.5).astype(np.uint8), connectivity=8)
        area = np.bincount(labels.ravel(), weights=mask.ravel(), minlength=n)[1:]
        radii.append(np.sqrt(area[stats[1:, cv2.CC_STAT_AREA] >= MIN_BLOB_PIXELS] / np.pi))
    radii = np.concatenate(radii) if radii else np.zeros(0)
    return float(np.quantile(radii, quantile)) if len(radii) else None


def fruit_relevance(masks: np.ndarray, dilate_radii: float) -> np.ndarray | None:
    """(N, H, W) bool: pixels within `dilate_radii` fruit radii (in pixels, `fruit_pixel_radius`) of any fruit
    pixel; None when the masks hold no fruit to measure."""
    radius = fruit_pixel_radius(masks)
    if radius is None:
        return None
    r = max(1, int(round(dilate_radii * radius)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return np.stack([cv2.dilate((m > 0).astype(np.uint8), kernel) > 0 for m in masks])


def fruit_view_share(cameras: Cameras, masks: np.ndarray, points: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    """(P,) for points (P, 3) in the cameras' frame and masks (N, H, W) in [0, 1]: of the views whose image holds a
    point's projection, the share whose mask shows fruit (≥ 0.5) at that pixel. Occlusion is ignored: a fruit
    hidden by a leaf in a view loses that view's vote. Points that no view sees get 0."""
    share = np.zeros(len(points), np.float32)
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk]
        seen, fruit = np.zeros(len(p), np.int32), np.zeros(len(p), np.int32)
        for i in range(len(cameras)):
            u, v, ok, _ = cameras.pixels(i, p)
            seen += ok
            fruit[ok] += masks[i][v[ok], u[ok]] >= 0.5
        share[start:start + chunk] = fruit / np.maximum(seen, 1)
    return share


def fruit_model_radius(cameras: Cameras, masks: np.ndarray, centre: np.ndarray) -> float | None:
    """A whole fruit's radius in the cameras' units: the WHOLE_FRUIT_QUANTILE of the masks' blob radii in pixels at
    the median distance of the cameras from `centre` (3,); None when the masks hold no fruit to measure."""
    radius_px = fruit_pixel_radius(masks, WHOLE_FRUIT_QUANTILE)
    if radius_px is None:
        return None
    distance = float(np.median(np.linalg.norm(cameras.centres - np.asarray(centre), axis=1)))
    return radius_px * distance / float(np.median(cameras.fx))


def fruit_seed_points(cameras: Cameras, masks: np.ndarray, roi: ROI, min_share: float, spacing: float) -> np.ndarray:
    """(K, 3) points of a grid of `spacing` (coarser where the ROI would need more than SEED_GRID_MAX points) over the
    ROI that at least `min_share` of their views see as fruit."""
    lo, hi = np.asarray(roi.lo, np.float64), np.asarray(roi.hi, np.float64)
    spacing = max(spacing, float(np.prod(hi - lo) / SEED_GRID_MAX) ** (1 / 3))
    return fruit_grid_points(cameras, masks, [np.arange(lo[a] + spacing / 2, hi[a], spacing) for a in range(3)],
                             min_share)


def fruit_grid_points(cameras: Cameras, masks: np.ndarray, axes: list[np.ndarray], min_share: float) -> np.ndarray:
    """(K, 3) points of the grid axes[0] × axes[1] × axes[2] (coordinates per axis) that at least `min_share` of
    their views see as fruit (`fruit_view_share`)."""
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return grid[fruit_view_share(cameras, masks, grid) >= min_share]
