"""Random non-overlapping fruit layouts for counter tests: isolated fruit and touching clusters."""

from __future__ import annotations

import numpy as np


def touching_cluster(k: int, base: np.ndarray, radii: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """k centres, each new fruit touching a random earlier one; radii (k,) bounding radii."""
    centres = [np.asarray(base, float)]
    tries = 0
    while len(centres) < k:
        tries += 1
        if tries > 10000:
            raise RuntimeError("could not grow the cluster")
        j = rng.integers(len(centres))
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        c = centres[j] + d * (radii[j] + radii[len(centres)])
        if all(np.linalg.norm(c - o) >= radii[i] + radii[len(centres)] - 1e-9 for i, o in enumerate(centres)):
            centres.append(c)
    return np.array(centres)


def layout(groups: list[int], radius: float, spread: float, rng: np.random.Generator, spacing_radii: float = 14.0):
    """Groups of touching fruit (sizes in `groups`) placed on a coarse grid far apart.

    Returns centres (K, 3) and semi-axes (K, 3) of spheres with sizes radius * (1 ± spread) uniform."""
    centres, radii = [], []
    side = int(np.ceil(np.sqrt(len(groups))))
    for g, k in enumerate(groups):
        r = radius * rng.uniform(1 - spread, 1 + spread, k)
        base = np.array([g % side, g // side, 0.0]) * spacing_radii * radius
        centres.append(touching_cluster(k, base, r, rng))
        radii.append(r)
    r = np.concatenate(radii)
    return np.concatenate(centres), np.repeat(r[:, None], 3, 1)
