"""Fruit masks (N, H, W) -> the pixels near fruit (N, H, W) bool, where the fits spend part of their rays and crops.

A view is mostly leaves, sky and ground; a uniform sampler spends a fruit's share of the image on it, which
for a plum at 256² is a few rays a step. Sampling a share of the rays (NeRF) or crops (splat) from the
fruit, its borders and what lies in front of it (the mask dilated by about a fruit's own radius in pixels,
measured from the masks) spends the budget where the count is decided; the uniform rest keeps the scene
around it consistent, so no floaters appear there to be mistaken for fruit.

Masks and cameras -> for points in space, the share of the views that see fruit there (`fruit_view_share`),
where the NeRF's density starts solid besides the SfM points.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from fruitsplat.capture import Cameras

MIN_BLOB_PIXELS = 4  # smaller mask blobs are slivers of occluded fruit: they say nothing about a fruit's size


def fruit_pixel_radius(masks: np.ndarray) -> float | None:
    """The median radius in pixels (sqrt(area / π)) of the fruit blobs of the masks (N, H, W) in [0, 1] (soft masks
    counted by area); None when no blob is large enough to measure."""
    radii = []
    for mask in masks:
        n, labels, stats, _ = cv2.connectedComponentsWithStats((mask >= 0.5).astype(np.uint8), connectivity=8)
        area = np.bincount(labels.ravel(), weights=mask.ravel(), minlength=n)[1:]
        radii.append(np.sqrt(area[stats[1:, cv2.CC_STAT_AREA] >= MIN_BLOB_PIXELS] / np.pi))
    radii = np.concatenate(radii) if radii else np.zeros(0)
    return float(np.median(radii)) if len(radii) else None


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
