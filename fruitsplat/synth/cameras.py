"""CameraParams + a scene's crown -> Cameras around the tree (random hemisphere or rings), looking at the crown."""

from __future__ import annotations

import warnings

import numpy as np

from fruitsplat.capture import Cameras
from fruitsplat.frames import look_at_c2w
from fruitsplat.synth.config import CameraParams, Placement

AIM_JITTER = 0.1  # look-at points scatter by this fraction of the crown radius, so views are not all centred


def focal_px(p: CameraParams) -> float:
    """Focal length in pixels of a `focal_mm` lens on a `sensor_mm`-wide sensor."""
    return p.focal_mm / p.sensor_mm * p.resolution


def auto_distance(p: CameraParams, crown_radii: np.ndarray) -> float:
    """Distance from the crown centre at which the crown's width fills `fill` of the image width."""
    half_fov = np.arctan(0.5 * p.sensor_mm / p.focal_mm)
    return float(crown_radii[:2].max() / (p.fill * np.tan(half_fov)))


def place_cameras(p: CameraParams, crown_centre: np.ndarray, crown_radii: np.ndarray) -> Cameras:
    if p.n_views < 1:
        raise ValueError(f"cameras.n_views must be >= 1, got {p.n_views}")
    rng = np.random.default_rng(p.seed)
    distance = p.distance if p.distance > 0 else auto_distance(p, crown_radii)
    if distance <= crown_radii.max():
        warnings.warn(f"cameras.distance={distance:.2f} m puts cameras inside the crown (radius {crown_radii.max()})",
                      stacklevel=2)
    lo, hi = np.radians(p.min_elevation_deg), np.radians(p.max_elevation_deg)
    if Placement(p.placement) == Placement.hemisphere:
        # uniform on the band of the sphere between the two elevations
        elevation = np.arcsin(rng.uniform(np.sin(lo), np.sin(hi), p.n_views))
        azimuth = rng.uniform(0, 2 * np.pi, p.n_views)
    else:
        rings = max(1, min(p.rings, p.n_views))
        per_ring = np.full(rings, p.n_views // rings)
        per_ring[: p.n_views % rings] += 1
        levels = np.linspace(lo, hi, rings)
        elevation = np.repeat(levels, per_ring)
        azimuth = np.concatenate([np.linspace(0, 2 * np.pi, n, endpoint=False) + r * np.pi / max(n, 1)
                                  for r, n in enumerate(per_ring)])
    dirs = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)
    eyes = crown_centre + distance * dirs
    aims = crown_centre + AIM_JITTER * crown_radii * rng.uniform(-1, 1, (p.n_views, 3))
    c2w = np.stack([look_at_c2w(e, a) for e, a in zip(eyes, aims)])
    width = p.resolution
    height = int(round(width / p.aspect))
    f = focal_px(p)
    return Cameras(c2w, f, f, width / 2, height / 2, width, height)
