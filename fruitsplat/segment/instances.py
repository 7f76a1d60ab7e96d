"""Fruit masks (N, H, W) -> fruit instance maps (N, H, W) int32, for data whose views name no fruit instances.

Each view's mask is cut into the fruit it is made of without knowing them. Inside a convex silhouette the
distance to the mask's edge rises to one peak region with no dip on the way, so a local peak of that distance
map of height h is a fruit of its own where the pixels at distance ≥ `core_fraction` × h around it (its core)
reach no higher peak: two fruit whose silhouettes touch or overlap a little meet at a neck narrower than the
smaller of them, however different their sizes, while the peaks along one fruit's ridge share a core with its
highest. Every other mask pixel joins the nearest core of its component. Silhouettes that overlap more than
that stay one id; the count reads no evidence from an id larger than one fruit can be
(count.instances.point_labels).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

MASK_THRESHOLD = 0.5  # a soft mask's pixel is fruit where at least half of it is
EIGHT = np.ones((3, 3), bool)  # 8-connected neighbours


def view_instances(mask: np.ndarray, core_fraction: float) -> np.ndarray:
    """(H, W) int32 instance ids (0: no fruit) of one view's fruit mask (H, W) in [0, 1]. Two discs of radius r
    whose centres lie d apart in the image get two ids where d > 2 r sqrt(1 - core_fraction²)."""
    fruit = mask >= MASK_THRESHOLD
    fruit_u8 = fruit.astype(np.uint8)
    n, components = cv2.connectedComponents(fruit_u8, connectivity=8)
    ids = np.zeros(mask.shape, np.int32)
    if n <= 1:
        return ids
    dist = cv2.distanceTransform(fruit_u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    _, peaks = cv2.connectedComponents((fruit & (dist >= ndimage.maximum_filter(dist, footprint=EIGHT))).astype(
        np.uint8), connectivity=8)
    next_id = 1
    for index, box in enumerate(ndimage.find_objects(components)):
        inside = components[box] == index + 1
        labels = np.unique(peaks[box][inside & (peaks[box] > 0)])
        out = ids[box]
        if len(labels) <= 1:
            out[inside] = next_id
            next_id += 1
            continue
        d = np.where(inside, dist[box], 0.0)
        heights = np.asarray(ndimage.maximum(d, peaks[box], labels))
        spots = [tuple(np.argwhere(peaks[box] == lab)[0]) for lab in labels]
        cores = np.zeros(d.shape, np.int32)
        order = np.argsort(-heights, kind="stable")  # the highest first: of equal ones, the earlier
        for rank, k in enumerate(order):
            _, core = cv2.connectedComponents((d >= core_fraction * heights[k]).astype(np.uint8), connectivity=8)
            mine = core[spots[k]]
            if not any(core[spots[j]] == mine for j in order[:rank]):  # no higher peak shares its core: a fruit
                cores[core == mine] = next_id
                next_id += 1
        # every other pixel of the component joins the core nearest to it
        rows, cols = ndimage.distance_transform_edt(cores == 0, return_distances=False, return_indices=True)
        out[inside] = cores[rows, cols][inside]
    return ids


def mask_instances(masks: np.ndarray, core_fraction: float) -> np.ndarray:
    """(N, H, W) int32: `view_instances` of every view's mask (N, H, W)."""
    return np.stack([view_instances(m, core_fraction) for m in masks])
