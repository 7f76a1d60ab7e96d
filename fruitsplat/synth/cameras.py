"""CameraParams + a scene's crown -> Cameras around the tree (random hemisphere or rings), looking at the crown, or
along a row (a walk down one side, a turn at its end, back up the other), looking at the row."""

from __future__ import annotations

import warnings

import numpy as np

from fruitsplat.capture import Cameras
from fruitsplat.frames import look_at_c2w
from fruitsplat.io.images import FULL_FRAME_WIDTH_MM
from fruitsplat.synth.config import CameraParams, Placement

AIM_JITTER = 0.1  # look-at points scatter by this fraction of the crown radius, so views are not all centred
WALK_STEP_JITTER = 0.05  # a walker's camera wanders by this share of the distance between frames
WALK_YAW_JITTER_DEG = 8.0  # ... and turns away from square-on by up to this much


def focal_px(p: CameraParams) -> float:
    """Focal length in pixels of a `focal_mm` lens on a full-frame (36 mm wide) sensor."""
    return p.focal_mm / FULL_FRAME_WIDTH_MM * p.resolution


def auto_distance(p: CameraParams, crown_radii: np.ndarray) -> float:
    """Distance from the crown centre at which the crown's width fills `fill` of the image width."""
    half_fov = np.arctan(0.5 * FULL_FRAME_WIDTH_MM / p.focal_mm)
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


def walk_distance(p: CameraParams, top: float) -> float:
    """Distance from the row's line at which the row, ground to `top`, fills `fill` of the image height."""
    half_vfov = np.arctan(0.5 * FULL_FRAME_WIDTH_MM / p.aspect / p.focal_mm)
    return float(top / 2 / (p.fill * np.tan(half_vfov)))


def walk_row(p: CameraParams, trunks: np.ndarray, top: float, spacing: float) -> Cameras:
    """A walk past a row along x (trunks (T, 3) on y = 0, the trees `top` high): down the y < 0 side from half a
    spacing before the first trunk to as far past the last, a half circle around the row's end, back up the y > 0
    side; frames equally spaced along the path (`stride` metres apart, else `n_views` in all), as a video's frames
    at a stride, each looking square-on at the row (in the turn: at the end tree) at half its height, with a
    walker's wander."""
    rng = np.random.default_rng(p.seed)
    d = p.distance if p.distance > 0 else walk_distance(p, top)
    x0, x1 = trunks[:, 0].min() - spacing / 2, trunks[:, 0].max() + spacing / 2
    straight, turn = x1 - x0, np.pi * d
    n = int(np.ceil((2 * straight + turn) / p.stride)) if p.stride > 0 else p.n_views
    if n < 2:
        raise ValueError(f"cameras.n_views must be >= 2 for a row walk, got {n}")
    s = (np.arange(n) + 0.5) * (2 * straight + turn) / n  # arc length along the path
    eyes, aims = np.empty((n, 3)), np.empty((n, 3))
    for i, si in enumerate(s):
        if si < straight:  # down the first side
            eyes[i] = [x0 + si, -d, p.height]
            aims[i] = [x0 + si, 0.0, top / 2]
        elif si < straight + turn:  # around the end, looking at the end tree
            a = -np.pi / 2 + (si - straight) / d
            eyes[i] = [x1 + d * np.cos(a), d * np.sin(a), p.height]
            aims[i] = [x1 - spacing / 2, 0.0, top / 2]
        else:  # back up the other side
            eyes[i] = [x1 - (si - straight - turn), d, p.height]
            aims[i] = [eyes[i][0], 0.0, top / 2]
    step = (2 * straight + turn) / n
    eyes += rng.normal(0, WALK_STEP_JITTER * step, eyes.shape)
    yaw = np.radians(WALK_YAW_JITTER_DEG) * rng.uniform(-1, 1, n)
    rel = aims - eyes
    aims = eyes + np.stack([rel[:, 0] * np.cos(yaw) - rel[:, 1] * np.sin(yaw),
                            rel[:, 0] * np.sin(yaw) + rel[:, 1] * np.cos(yaw), rel[:, 2]], 1)
    c2w = np.stack([look_at_c2w(e, a) for e, a in zip(eyes, aims)])
    width = p.resolution
    height = int(round(width / p.aspect))
    f = focal_px(p)
    return Cameras(c2w, f, f, width / 2, height / 2, width, height)
