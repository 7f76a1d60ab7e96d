"""Scene + Cameras -> per view RGB, exact fruit mask, fruit instance ids and depth, by ray casting with open3d (Embree).

Shading: Lambert + ambient with shadow rays toward the sun; albedo from per-triangle colours, the
ground from world-space noise; a sky gradient behind. With supersampling, RGB and the fruit mask are
averages over the same sub-pixel rays, so the mask is the fruit's area fraction of each pixel, as soft
as the image's fruit edges; instance ids and depth come from the ray through each pixel centre (exact
for that ray, and the hard mask the evaluation uses: instance >= 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fruitsplat.capture import Cameras
from fruitsplat.deps import open3d as _open3d
from fruitsplat.synth.config import RenderParams
from fruitsplat.synth.scene import FRUIT, GROUND, LEAF, Scene, hsv_to_rgb
from fruitsplat.synth.texture import ValueNoise

SHADOW_EPS = 1e-3  # metres: shadow rays start this far off the surface
GROUND_CELLS = (0.5, 0.12, 0.03)  # metres: soil/grass patches down to tufts
GROUND_WEIGHTS = (0.4, 0.35, 0.25)
# one sun, from the side and above, so every crown has a lit and a shadowed half (as a sunny orchard)
SUN_AZIMUTH_DEG = 35.0
SUN_ELEVATION_DEG = 55.0
AMBIENT = 0.35  # sky light: shadowed leaves stay visible
DIFFUSE = 0.75  # sunlight at normal incidence
SKY_HORIZON = (0.85, 0.9, 0.95)  # RGB, blended to the zenith's with the view ray's elevation
SKY_ZENITH = (0.35, 0.55, 0.85)
GROUND_CONTRAST = 3.0  # gain on the noise that mixes dark and light ground: SfM needs strong texture


@dataclass
class View:
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    mask: np.ndarray  # (H, W) float32 in [0, 1]: the fruit's share of the pixel's sub-pixel rays
    instance: np.ndarray  # (H, W) int32 fruit id, -1 elsewhere
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 for sky


class Renderer:
    """Holds the ray-casting structure of one scene; `render(cameras, i)` gives one View."""

    def __init__(self, scene: Scene, params: RenderParams):
        o3d = _open3d()

        self._o3d = o3d
        self.scene, self.p = scene, params
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(scene.mesh.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(scene.mesh.triangles.astype(np.int32))
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(mesh)
        az, el = np.radians(SUN_AZIMUTH_DEG), np.radians(SUN_ELEVATION_DEG)
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        dark, light = hsv_to_rgb(np.array([[0.2, 0.55, 0.28], [0.14, 0.45, 0.55]]))
        self.ground_dark, self.ground_light = dark, light
        self.ground_noise = ValueNoise(2, GROUND_CELLS, GROUND_WEIGHTS, seed=scene.params.seed)

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        rays = self._o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32, copy=False))
        hits = self.rc.cast_rays(rays)
        return {k: hits[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_normals")}

    def _is_fruit(self, hits: dict) -> np.ndarray:
        hit = np.isfinite(hits["t_hit"])
        prim = np.where(hit, hits["primitive_ids"], 0).astype(np.int64)
        return hit & (self.scene.mesh.label[prim] == FRUIT)

    def _shade(self, origins: np.ndarray, dirs: np.ndarray, hits: dict) -> np.ndarray:
        t = hits["t_hit"]
        hit = np.isfinite(t)
        rgb = np.empty((len(t), 3), np.float32)
        up = np.clip(dirs[~hit, 2], 0, 1)[:, None] ** 0.5
        rgb[~hit] = (1 - up) * np.asarray(SKY_HORIZON) + up * np.asarray(SKY_ZENITH)
        prim = hits["primitive_ids"][hit].astype(np.int64)
        points = origins[hit] + dirs[hit] * t[hit, None]
        normals = hits["primitive_normals"][hit]
        label = self.scene.mesh.label[prim]
        # Shade with the normal on the sun's side for leaves (thin and translucent: both sides glow
        # alike, so a leaf looks the same from every view, as SfM needs) and on the camera's side
        # for everything else (closed surfaces).
        toward = np.where(label == LEAF, -(normals @ self.sun.astype(np.float32)), np.sum(normals * dirs[hit], axis=1))
        normals[toward > 0] *= -1
        albedo = self.scene.mesh.albedo[prim]
        on_ground = label == GROUND
        if on_ground.any():
            noise = self.ground_noise(points[on_ground])
            mix = np.clip((noise[:, :1] - 0.5) * GROUND_CONTRAST + 0.5, 0, 1)
            albedo[on_ground] = (1 - mix) * self.ground_dark + mix * self.ground_light + 0.15 * (noise - 0.5)
        lambert = np.clip(normals @ self.sun.astype(np.float32), 0, None)
        if self.p.shadows:
            lit_idx = np.flatnonzero(lambert > 0)
            start = points[lit_idx] + normals[lit_idx] * SHADOW_EPS
            rays = self._o3d.core.Tensor(np.hstack([start, np.broadcast_to(self.sun, start.shape)]).astype(np.float32, copy=False))
            occluded = self.rc.test_occlusions(rays).numpy().astype(bool)
            lambert[lit_idx[occluded]] = 0.0
        light = AMBIENT + DIFFUSE * lambert
        rgb[hit] = np.clip(albedo * light[:, None], 0, 1)
        return rgb

    def render(self, cameras: Cameras, i: int) -> View:
        h, w = cameras.height, cameras.width
        origins, dirs = (a.astype(np.float32) for a in cameras.rays(i))
        centre_hits = self._cast(origins, dirs)
        s = max(1, int(self.p.supersample))
        is_fruit = self._is_fruit(centre_hits)
        if s == 1:
            rgb = self._shade(origins, dirs, centre_hits).reshape(h, w, 3)
            mask = is_fruit.reshape(h, w).astype(np.float32)
        else:
            v, u = np.mgrid[0 : h * s, 0 : w * s]
            o_ss, d_ss = (a.astype(np.float32) for a in cameras.rays_at(i, (u.ravel() + 0.5) / s, (v.ravel() + 0.5) / s))
            hits = self._cast(o_ss, d_ss)
            rgb = self._shade(o_ss, d_ss, hits).reshape(h, s, w, s, 3).mean((1, 3))
            mask = self._is_fruit(hits).reshape(h, s, w, s).mean((1, 3), dtype=np.float32)
        t = centre_hits["t_hit"]
        hit = np.isfinite(t)
        prim = np.where(hit, centre_hits["primitive_ids"], 0).astype(np.int64)
        instance = np.where(is_fruit, self.scene.mesh.instance[prim], -1).astype(np.int32)
        depth = np.where(hit, t * (dirs @ cameras.forward[i].astype(np.float32)), 0.0).astype(np.float32)
        return View(rgb.astype(np.float32), mask, instance.reshape(h, w), depth.reshape(h, w))
