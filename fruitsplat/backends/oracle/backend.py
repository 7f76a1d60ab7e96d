"""A synthetic capture's depth and instance maps -> OracleField: the true surfaces the training views see.

Every pixel of every training view is lifted to the surface point its depth says it shows, thinned to a grid of
`samples_per_radius` per fruit radius, and kept where at least `min_views` views see it (the depth test of the
simulated SfM points). The field is dense within a thin shell around those points and empty elsewhere; its fruit
probability is 1 where the nearest surface point is fruit (instance map > 0) and 0 elsewhere. It is what a
perfectly trained field of these views would be, so the exporter and counter run on it give the pipeline's
ceiling for a preset, seed and capture: fruit no view sees twice stay missing, as they would for any backend.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from fruitsplat.backends.base import (Backend, Field, ScheduleStage, model_frame_of, register_backend,
                                     working_to_model)
from fruitsplat.backends.oracle.config import OracleConfig
from fruitsplat.capture import ROI, Cameras, Capture
from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity
from fruitsplat.io.images import _imread
from fruitsplat.io.nerfstudio import TRANSFORMS, dataset_frames
from fruitsplat.synth.sparse import views_seeing

DENSE = 1e6  # the shell's density (1 / model units): opaque over any export step, whatever the threshold
SHELL = math.sqrt(3) / 2  # a grid point is within this many spacings of any surface the grid's cells cross


class OracleField(Field):
    """Density DENSE within `shell` of the surface points (model frame), fruit_prob and rgb of the nearest one."""

    def __init__(self, points: np.ndarray, fruit: np.ndarray, rgb: np.ndarray, spacing: float, shell: float):
        """points (P, 3), fruit (P,) bool, rgb (P, 3); `spacing`: the points' grid; `shell`: the dense shell's
        half-thickness."""
        self.points, self.fruit, self.rgb, self.spacing, self.shell = points, fruit, rgb, spacing, shell
        self.tree = cKDTree(points)
        self.fruit_tree = cKDTree(points[fruit]) if fruit.any() else None

    def prefiltered(self, spacing: float) -> "OracleField":
        """Thick enough that a grid of `spacing` cannot step over the surface between its samples."""
        return OracleField(self.points, self.fruit, self.rgb, self.spacing, SHELL * (spacing + self.spacing))

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pts = points.detach().cpu().double().numpy()
        dist, idx = self.tree.query(pts, distance_upper_bound=self.shell)
        hit = np.isfinite(dist)
        nearest = np.where(hit, idx, 0)
        density = np.where(hit, DENSE, 0.0)
        fruit_prob = np.where(hit, self.fruit[nearest], False).astype(np.float32)
        rgb = np.where(hit[:, None], self.rgb[nearest], 0.0).astype(np.float32)
        dev = points.device
        return (torch.from_numpy(density).float().to(dev), torch.from_numpy(fruit_prob).to(dev),
                torch.from_numpy(rgb).to(dev))

    def fruit_support(self, points: torch.Tensor, threshold: float, min_density: float) -> torch.Tensor:
        """Points with a fruit sample within the shell: the only ones whose nearest sample can be fruit."""
        if self.fruit_tree is None:
            return torch.zeros(len(points), dtype=torch.bool, device=points.device)
        if threshold <= 0:
            return torch.ones(len(points), dtype=torch.bool, device=points.device)
        dist, _ = self.fruit_tree.query(points.detach().cpu().double().numpy(), distance_upper_bound=self.shell)
        return torch.from_numpy(np.isfinite(dist)).to(points.device)

    def support_boxes(self, threshold: float, min_density: float) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The fruit samples' grid cells, grown by the shell."""
        if threshold <= 0:
            return None
        fruit = self.points[self.fruit]
        cell = 4 * self.shell
        cells = np.unique(np.floor(fruit / cell), axis=0) if len(fruit) else np.zeros((0, 3))
        lo, hi = cells * cell - self.shell, (cells + 1) * cell + self.shell
        return torch.from_numpy(lo).float(), torch.from_numpy(hi).float()


@register_backend("oracle")
class OracleBackend(Backend):
    """The ceiling backend: no training, the Field is read from the synthetic dataset's exact maps."""

    config_type = OracleConfig

    def __init__(self, cfg: OracleConfig | None = None, device: str | torch.device = "cpu"):
        super().__init__(cfg, device)
        self.surface: OracleField | None = None

    def build(self, capture: Capture, generator: torch.Generator) -> None:
        if capture.fruit is None or not capture.fruit.radius:
            raise ConfigError("backend=oracle needs the fruit radius of a synthetic dataset (scene.json)")
        self.to_model = model_frame_of(capture)
        depths, fruit_px = exact_maps(capture)
        to_model = working_to_model(self.to_model, capture)
        spacing = capture.fruit.radius / self.cfg.samples_per_radius  # working frame
        margin = self.cfg.margin_radii * capture.fruit.radius
        box = ROI(tuple(np.asarray(capture.roi.lo) - margin), tuple(np.asarray(capture.roi.hi) + margin))
        points, fruit, rgb = surface_samples(capture, depths, fruit_px, spacing, box)
        seen = views_seeing(capture.cameras, depths, points, self.cfg.depth_tolerance) >= self.cfg.min_views
        spacing_model = spacing * to_model.scale
        self.surface = OracleField(to_model.apply_points(points[seen]), fruit[seen], rgb[seen], spacing_model,
                                   SHELL * spacing_model)

    def prepare(self, capture: Capture) -> None:
        return None

    def train_step(self, step: int, stage: ScheduleStage, generator: torch.Generator) -> dict[str, float]:
        raise ConfigError("backend=oracle has nothing to train; keep backend.steps=0")

    def learning_rates(self) -> list[tuple[dict, float]]:
        return []

    def render(self, cameras: Cameras, i: int, world: bool = True) -> dict[str, np.ndarray]:
        """The nearest surface sample per pixel (a point z-buffer): holes read as background (alpha 0)."""
        cams = cameras.transformed(self.to_model) if world else cameras
        f = self.surface
        u, v, ok, z = cams.pixels(i, f.points)
        pixel, z, idx = v[ok] * cams.width + u[ok], z[ok], np.nonzero(ok)[0]
        order = np.lexsort((z, pixel))  # by pixel, nearest first
        first = np.unique(pixel[order], return_index=True)[1]
        winner, where = idx[order][first], pixel[order][first]
        n = cams.width * cams.height
        rgb, fruit, depth, alpha = np.zeros((n, 3), np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32), \
            np.zeros(n, np.float32)
        rgb[where], fruit[where], alpha[where] = f.rgb[winner], f.fruit[winner], 1.0
        depth[where] = z[order][first] / self.to_model.scale
        shape = (cams.height, cams.width)
        return {"rgb": rgb.reshape(*shape, 3), "fruit": fruit.reshape(shape), "depth": depth.reshape(shape),
                "alpha": alpha.reshape(shape)}

    def field(self, capture: Capture) -> tuple[OracleField, ROI, Similarity]:
        to_model = working_to_model(self.to_model, capture)
        return self.surface, capture.roi.transformed(to_model), to_model.inverse()

    def state_dict(self, training: bool) -> dict:
        f = self.surface
        return {"points": torch.from_numpy(f.points), "fruit": torch.from_numpy(f.fruit),
                "rgb": torch.from_numpy(f.rgb), "spacing": f.spacing, "shell": f.shell}

    def load_state_dict(self, state: dict, training: bool) -> None:
        self.surface = OracleField(state["points"].cpu().numpy(), state["fruit"].cpu().numpy(),
                                   state["rgb"].cpu().numpy(), state["spacing"], state["shell"])


def exact_maps(capture: Capture) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's depth (N, H, W, working-frame units along the optical axis, 0: sky) and fruit pixels
    (N, H, W) bool of the capture's views, at the capture's image size."""
    root, meta, frames = dataset_frames(capture)
    unit = float(meta.get("depth_unit_scale_factor", 0.0))
    missing = [n for n in capture.names if not {"depth_file_path", "instance_path"} <= set(frames.get(n, {}))]
    if not unit or missing:
        raise ConfigError(f"backend=oracle reads a synthetic dataset's depth and instance maps (data=synthetic or a "
                          f"fruitsplat-synth folder); {root / TRANSFORMS} has none for {len(missing) or 'any'} "
                          "of the views")
    size = (capture.width, capture.height)
    depths = np.empty((len(capture), capture.height, capture.width), np.float32)
    fruit = np.empty(depths.shape, bool)
    for k, name in enumerate(capture.names):
        depth = _imread(root / frames[name]["depth_file_path"], cv2.IMREAD_UNCHANGED)
        instance = _imread(root / frames[name]["instance_path"], cv2.IMREAD_UNCHANGED)
        depths[k] = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST) * unit / capture.to_input.scale
        fruit[k] = cv2.resize(instance, size, interpolation=cv2.INTER_NEAREST) > 0
    return depths, fruit


def surface_samples(capture: Capture, depths: np.ndarray, fruit_px: np.ndarray, spacing: float,
                    box: ROI) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel with a depth lifted to its surface point and thinned to one sample per grid cell of `spacing`
    inside `box` -> points (P, 3) (cell means), fruit (P,) (most of the cell's pixels are fruit), rgb (P, 3)."""
    lo = np.asarray(box.lo)
    keys, fruit_sum, rgb_sum, xyz_sum = [], [], [], []
    cells = np.ceil((np.asarray(box.hi) - lo) / spacing).astype(np.int64) + 1
    for i in range(len(capture)):
        v, u = np.nonzero(depths[i] > 0)
        origins, dirs = capture.cameras.rays_at(i, u + 0.5, v + 0.5)
        along = dirs @ capture.cameras.forward[i]
        points = origins + dirs * (depths[i, v, u] / along)[:, None]
        inside = box.contains(points)
        points, v, u = points[inside], v[inside], u[inside]
        c = np.floor((points - lo) / spacing).astype(np.int64)
        keys.append((c[:, 0] * cells[1] + c[:, 1]) * cells[2] + c[:, 2])
        xyz_sum.append(points)
        fruit_sum.append(fruit_px[i, v, u])
        rgb_sum.append(capture.image(i)[v, u])
    key, cell = np.unique(np.concatenate(keys), return_inverse=True)
    count = np.bincount(cell, minlength=len(key)).astype(np.float64)
    mean = lambda values: np.stack([np.bincount(cell, values[:, j], len(key)) for j in range(values.shape[1])],  # noqa: E731
                                   1) / count[:, None]
    points = mean(np.concatenate(xyz_sum))
    fruit = np.bincount(cell, np.concatenate(fruit_sum).astype(np.float64), len(key)) / count > 0.5
    rgb = mean(np.concatenate(rgb_sum).astype(np.float64)).astype(np.float32)
    return points, fruit, rgb
