"""Tiny ray-cast test scenes: a textured ground and boxes (for SfM) plus spheres standing in for fruit."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from fruitsplat.capture import ROI, Cameras, Capture, FruitSpec
from fruitsplat.frames import look_at_c2w
from fruitsplat.synth.texture import ValueNoise


def ring_cameras(n: int, radius: float, height: float, target, width: int, height_px: int,
                 fov_deg: float = 50.0) -> Cameras:
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    target = np.asarray(target, float)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, height)], 1) + target * [1, 1, 0]
    c2w = np.stack([look_at_c2w(e, target) for e in eyes])
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return Cameras(c2w, f, f, width / 2, height_px / 2, width, height_px)


def _box(lo, hi) -> o3d.t.geometry.TriangleMesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mesh = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    mesh.translate(lo)
    return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def _sphere(centre, r) -> o3d.t.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_sphere(r, resolution=12)
    mesh.translate(np.asarray(centre, float))
    return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def render_scene(cameras: Cameras, fruit_centres: np.ndarray, fruit_radius: float, seed: int = 0):
    """RGB (N, H, W, 3) and fruit masks (N, H, W) of a textured ground, three boxes and red spheres."""
    scene = o3d.t.geometry.RaycastingScene()
    for lo, hi in (((-4, -4, -0.1), (4, 4, 0.0)), ((-1.5, 0.5, 0), (-0.5, 1.5, 1.2)),
                   ((0.6, -1.4, 0), (1.4, -0.4, 0.8)), ((-0.3, -0.3, 0), (0.3, 0.3, 0.5))):
        scene.add_triangles(_box(lo, hi))
    fruit_ids = {scene.add_triangles(_sphere(c, fruit_radius)) for c in fruit_centres}
    texture = ValueNoise(3, (0.3, 0.08), (0.6, 0.4), seed)
    images, masks = [], []
    for i in range(len(cameras)):
        o, d = cameras.rays(i)
        hits = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
        t = hits["t_hit"].numpy()
        gid = hits["geometry_ids"].numpy()
        hit = np.isfinite(t)
        p = o + d * np.where(hit, t, 0)[:, None]
        rgb = np.where(hit[:, None], texture(p), [0.55, 0.7, 0.95])
        is_fruit = np.isin(gid, list(fruit_ids)) & hit
        rgb[is_fruit] = [0.8, 0.1, 0.1] * (0.7 + 0.3 * texture(p[is_fruit]))
        images.append(rgb.reshape(cameras.height, cameras.width, 3).astype(np.float32))
        masks.append(is_fruit.reshape(cameras.height, cameras.width).astype(np.float32))
    return np.stack(images), np.stack(masks)


def small_capture(n_views: int = 8, width: int = 64, height: int = 48, seed: int = 0) -> Capture:
    centres = np.array([[0.0, 0.0, 0.8], [0.25, 0.1, 0.7], [-0.2, 0.3, 0.9]])
    cams = ring_cameras(n_views, 3.5, 1.6, (0, 0, 0.5), width, height)
    images, masks = render_scene(cams, centres, 0.12, seed)
    return Capture(images=images, cameras=cams, names=[f"view_{i:03d}.png" for i in range(n_views)],
                   roi=ROI((-1, -1, 0), (1, 1, 1.5)), masks=masks, fruit=FruitSpec("apple", "sphere", 0.12))
