"""Capture -> trained Gaussians: initialisation, one coarse-to-fine training step with densification, checkpoint
state, the 3DGS PLY.

Training happens in the same model frame as the NeRF (ROI centre at the origin, largest ROI half-extent 1);
the capture's `to_input` keeps the way back to the input world frame.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from kornia.metrics import ssim
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from torch.profiler import record_function

from fruitsplat.backends.base import (Backend, ScheduleStage, model_frame_of, modelled_box, psnr, register_backend,
                                     working_to_model)
from fruitsplat.backends.loop import LOG_EVERY
from fruitsplat.backends.relevance import fruit_model_radius, fruit_relevance, fruit_seed_points
from fruitsplat.backends.splat.config import SplatConfig
from fruitsplat.backends.splat.field import FieldSettings, SplatField
from fruitsplat.backends.splat.gaussians import Densifier, Gaussians, init_gaussians, sphere_points
from fruitsplat.backends.splat.rasterize import Camera, RasterSettings, project, rasterize
from fruitsplat.backends.splat.sh import sh_to_rgb
from fruitsplat.capture import ROI, Cameras, Capture
from fruitsplat.frames import Similarity
from fruitsplat.io.images import write_bytes_atomic


SCENE_SCALE_MARGIN = 1.1  # gsplat's: the cameras' spread a little enlarged
BACKGROUND_RADIUS = 3.0  # the sky sphere's radius, in multiples of the farthest camera's distance from the ROI centre
SH_EVERY = 1000  # one more spherical-harmonics degree every this many steps, up to backend.sh_degree (3DGS's)
SSIM_WINDOW = 11  # pixels: the standard SSIM window
PROB_EPS = 1e-5  # rendered fruit probabilities are kept this far from 0 and 1, where BCE's gradient is infinite


def view_camera(cams: Cameras, i: int, device: torch.device) -> Camera:
    """The rasterizer's camera for view i of `cams` (OpenCV c2w)."""
    c2w = torch.as_tensor(cams.c2w[i], dtype=torch.float32, device=device)
    R = c2w[:3, :3].T.contiguous()
    return Camera(R, -R @ c2w[:3, 3], float(cams.fx[i]), float(cams.fy[i]), float(cams.cx[i]), float(cams.cy[i]),
                  cams.width, cams.height)


def planned_cap(cfg: SplatConfig, cameras: Cameras) -> int:
    """The Gaussian cap a fit on the training views `cameras` runs under: cfg.densify.max_gaussians, raised in
    proportion to the views' side (the square root of width × height at the schedule's last stage) where it is
    above cfg.densify.cap_side."""
    d = cfg.densify
    if d.cap_side <= 0:
        return d.max_gaussians
    stage = cameras.scaled(cfg.schedule[-1].downscale)
    side = math.sqrt(stage.width * stage.height)
    return max(d.max_gaussians, round(d.max_gaussians * side / d.cap_side))


def initial_colours(points: np.ndarray, cap: Capture, views: int, rng: np.random.Generator) -> np.ndarray:
    """(P, 3) mean colour of the pixels each point projects to in up to `views` random views (grey where none)."""
    total, hits = np.zeros((len(points), 3)), np.zeros(len(points))
    for i in rng.choice(len(cap), size=min(views, len(cap)), replace=False):
        u, v, ok, _ = cap.cameras.pixels(i, points)
        total[ok] += cap.image(i)[v[ok], u[ok]]
        hits += ok
    return np.where(hits[:, None] > 0, total / np.maximum(hits, 1)[:, None], 0.5)


@register_backend("splat")
class SplatBackend(Backend):
    """Semantic Gaussian splatting: Gaussians with a fruit logit, rasterized coarse to fine, densified as gsplat does."""

    config_type = SplatConfig
    nan_hint = "lower backend.lr.means"

    def __init__(self, cfg: SplatConfig | None = None, device: str | torch.device = "cpu"):
        super().__init__(cfg, device)
        self.gaussians: Gaussians | None = None
        self.scene_scale = 1.0
        self.densifier: Densifier | None = None

    # --- set-up ------------------------------------------------------------------------------------
    def plan(self, cameras: Cameras) -> SplatConfig:
        """The steps (`planned_steps`) and the Gaussian cap (`planned_cap`) the training views `cameras` need."""
        cfg = super().plan(cameras)
        densify = dataclasses.replace(cfg.densify, max_gaussians=planned_cap(cfg, cameras))
        return dataclasses.replace(cfg, densify=densify)

    def build(self, capture: Capture, generator: torch.Generator) -> None:
        """Gaussians at the SfM points, else random in the modelled box; plus a background sphere."""
        self.to_model = model_frame_of(capture)
        cap = capture.transformed(working_to_model(self.to_model, capture))
        c = self.cfg.init
        rng = np.random.default_rng(self.cfg.seed)
        lo, hi = modelled_box(cap.roi, c.box_scale, c.box_below)
        if cap.points is not None and len(cap.points):
            n_fill = max(0, c.n_box - int(cap.roi.contains(cap.points).sum()))
            roi_lo, roi_hi = np.asarray(cap.roi.lo), np.asarray(cap.roi.hi)
            inner = np.concatenate([cap.points, roi_lo + rng.random((n_fill, 3)) * (roi_hi - roi_lo)])
        else:
            inner = lo + rng.random((c.n_box, 3)) * (hi - lo)
        inner = np.concatenate([inner, self._fruit_seeds(cap, inner)])
        far = np.linalg.norm(cap.cameras.centres - cap.roi.centre, axis=1).max()
        shell = sphere_points(c.n_background, cap.roi.centre, BACKGROUND_RADIUS * far, rng) if c.n_background else np.zeros((0, 3))
        points = np.concatenate([inner, shell])
        g = init_gaussians(points, initial_colours(points, cap, c.colour_views, rng), self.cfg.sh_degree, generator)
        self.gaussians = self._to_device(g)
        centres = cap.cameras.centres
        # gsplat's scene scale: the cameras' spread (with gsplat's 10 % margin), which sets the step size of the means
        self.scene_scale = float(SCENE_SCALE_MARGIN * np.linalg.norm(centres - centres.mean(0), axis=1).max())
        self.gaussians.make_optimizers(self.cfg.lr, self.scene_scale)
        self.densifier = Densifier(self.cfg.densify, self.scene_scale, self.cfg.steps)

    def _fruit_seeds(self, model_cap: Capture, points: np.ndarray) -> np.ndarray:
        """(K, 3) model-frame grid points (`fruit_seed_points`, one fruit radius apart) that cfg.init.mask_init_share
        of their views see as fruit, less those within a grid step of `points` (N, 3)."""
        share = self.cfg.init.mask_init_share
        if share <= 0 or model_cap.masks is None:
            return np.zeros((0, 3))
        spacing = fruit_model_radius(model_cap.cameras, model_cap.masks, model_cap.roi.centre)
        if spacing is None:
            return np.zeros((0, 3))
        seeds = fruit_seed_points(model_cap.cameras, model_cap.masks, model_cap.roi, share, spacing)
        if len(points) and len(seeds):
            seeds = seeds[~np.isfinite(cKDTree(points).query(seeds, distance_upper_bound=spacing)[0])]
        return seeds

    def prepare(self, capture: Capture) -> None:
        """Per downscale factor of the schedule: the capture in the model frame, its images (N, H, W, 3) and masks
        (N, H, W) as tensors, and the pixels near fruit (N, H, W) bool where crops may centre (None without
        masks); and the order the views are visited in, fixed by the seed alone."""
        cap = capture.transformed(working_to_model(self.to_model, capture))
        self.levels = {}
        for stage in self.cfg.schedule:
            f = int(stage.downscale)
            if f not in self.levels:
                c = cap.downscaled(f)
                masks = near = None
                if c.masks is not None:
                    masks = torch.from_numpy(c.masks)
                    near = fruit_relevance(c.masks, self.cfg.fruit_dilate_radii)
                self.levels[f] = (c, torch.from_numpy(c.float_images()), masks,
                                  None if near is None else torch.from_numpy(near))
        self.order = torch.randperm(len(cap), generator=torch.Generator().manual_seed(self.cfg.seed))
        self.background = torch.tensor(self.cfg.background, dtype=torch.float32, device=self.device)

    def learning_rates(self) -> list[tuple[dict, float]]:
        return [(self.gaussians.optimizers["means"].param_groups[0], self.cfg.lr.means_final)]

    def _to_device(self, g: Gaussians) -> Gaussians:
        return Gaussians({k: v.detach().to(self.device) for k, v in g.params.items()})

    # --- rendering ---------------------------------------------------------------------------------
    @property
    def raster(self) -> RasterSettings:
        """The rasterizer's limits (named constants) with this config's kernel switch."""
        return RasterSettings(kernel=self.cfg.kernel.value)

    def _render(self, cam: Camera, sh_degree: int, background: torch.Tensor, with_depth: bool = True):
        """-> (rgb (H, W, 3), fruit (H, W), depth (H, W) model units or None, alpha (H, W), Projected)."""
        g = self.gaussians
        with record_function("fs/project"):
            proj = project(g.means, g.params["quats"], g.scales, g.opacities, cam, self.raster)
        centre = -cam.R.T @ cam.t
        sh = g.sh.index_select(0, proj.ids)
        dirs = None
        if sh_degree > 0:
            dirs = F.normalize(g.means.index_select(0, proj.ids) - centre, dim=-1)
        rgb = sh_to_rgb(sh, dirs, sh_degree)
        fruit = g.fruit_prob.index_select(0, proj.ids)
        parts = [rgb, fruit[:, None]] + ([proj.depths.detach()[:, None]] if with_depth else [])
        feats = torch.cat(parts, 1)
        bg = torch.cat([background, torch.zeros(feats.shape[1] - 3, device=self.device)])  # no fruit, no depth
        img, alpha = rasterize(proj, feats, cam, self.raster, n_geom=3, background=bg)
        depth = img[..., 4] / alpha.detach().clamp_min(1e-6) if with_depth else None
        return img[..., :3], img[..., 3], depth, alpha, proj

    def _active_sh(self, step: int) -> int:
        return min(self.cfg.sh_degree, step // SH_EVERY)

    @torch.no_grad()
    def render(self, cameras: Cameras, i: int, world: bool = True) -> dict[str, np.ndarray]:
        """One view -> rgb (H, W, 3), fruit (H, W) probability, depth (H, W) in world units, alpha (H, W)."""
        cams = cameras.transformed(self.to_model) if world else cameras
        bg = torch.tensor(self.cfg.background, dtype=torch.float32, device=self.device)
        rgb, fruit, depth, alpha, _ = self._render(view_camera(cams, i, self.device), self._active_sh(self.step), bg)
        return {"rgb": rgb.clamp(0, 1).cpu().numpy(), "fruit": fruit.clamp(0, 1).cpu().numpy(),
                "depth": (depth / self.to_model.scale).cpu().numpy(), "alpha": alpha.cpu().numpy()}

    # --- training ----------------------------------------------------------------------------------
    def train_step(self, step: int, stage: ScheduleStage, generator: torch.Generator) -> dict[str, float]:
        cfg, g = self.cfg, self.gaussians
        level_cap, images, masks, near = self.levels[int(stage.downscale)]
        i = int(self.order[step % len(self.order)])
        cam = view_camera(level_cap.cameras, i, self.device)
        x0 = y0 = 0
        h, w = cam.height, cam.width
        if stage.crop and (stage.crop < w or stage.crop < h):
            w, h = min(stage.crop, w), min(stage.crop, h)
            x0, y0 = self._crop_corner(cam, w, h, None if near is None else near[i], generator)
            cam = cam.crop(x0, y0, w, h)
        target = images[i, y0 : y0 + h, x0 : x0 + w].to(self.device)
        t0 = time.perf_counter()
        with record_function("fs/render"):
            rgb, fruit, _, _, proj = self._render(cam, self._active_sh(step), self.background, with_depth=False)
        proj.means2d.retain_grad()
        with record_function("fs/loss"):
            l1 = (rgb - target).abs().mean()
            d_ssim = 1 - ssim(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], SSIM_WINDOW).mean()
            loss = (1 - cfg.ssim_weight) * l1 + cfg.ssim_weight * d_ssim
            if masks is not None:
                m = masks[i, y0 : y0 + h, x0 : x0 + w].to(self.device)
                loss = loss + cfg.fruit_weight * F.binary_cross_entropy(fruit.clamp(PROB_EPS, 1 - PROB_EPS), m)
        t1 = time.perf_counter()
        with record_function("fs/backward"):
            g.zero_grad()
            loss.backward()
        with record_function("fs/densify"):
            if proj.means2d.grad is not None:
                fruit_grad = g.params["fruit_logits"].grad
                self.densifier.accumulate(g, proj.ids, proj.means2d.grad, w, h,
                                          None if fruit_grad is None else fruit_grad.index_select(0, proj.ids))
        with record_function("fs/optimizer"):
            g.step()
        with record_function("fs/densify"):
            self.densifier.refine(g, step, generator)
        logs = {"loss": float(loss.detach()), "seconds/render": t1 - t0, "seconds/backward": time.perf_counter() - t1}
        if step % LOG_EVERY == 0:
            logs.update(psnr=psnr(rgb.detach().clamp(0, 1), target), gaussians=len(g), width=w)
        return logs

    def _crop_corner(self, cam: Camera, w: int, h: int, near: torch.Tensor | None,
                     generator: torch.Generator) -> tuple[int, int]:
        """Top-left pixel of a w x h crop: with probability fruit_share centred on a random pixel near fruit
        (`near` (H, W) bool; clamped into the image), else uniform."""
        pick_fruit = self.cfg.fruit_share > 0 and near is not None and bool(near.any())
        if pick_fruit and float(torch.rand((), generator=generator)) < self.cfg.fruit_share:
            vs, us = torch.nonzero(near, as_tuple=True)
            k = int(torch.randint(len(vs), (1,), generator=generator))
            return (min(max(int(us[k]) - w // 2, 0), cam.width - w), min(max(int(vs[k]) - h // 2, 0), cam.height - h))
        return (int(torch.randint(cam.width - w + 1, (1,), generator=generator)),
                int(torch.randint(cam.height - h + 1, (1,), generator=generator)))

    # --- the Field the exporter samples ------------------------------------------------------------
    def splat_field(self, bounds: ROI) -> SplatField:
        """The Gaussians as a Field over `bounds` (model frame)."""
        g = self.gaussians
        rgb = sh_to_rgb(g.sh.detach(), None, 0)
        settings = FieldSettings(kernel=self.cfg.kernel.value)
        return SplatField(g.means.detach(), g.params["quats"].detach(), g.scales.detach(), g.opacities.detach(),
                          g.fruit_prob.detach(), rgb, bounds, settings)

    def modelled_roi(self, roi: ROI) -> ROI:
        """The box the Gaussians start in (init.box_scale, init.box_below), which densification fills in."""
        return ROI(*modelled_box(roi, self.cfg.init.box_scale, self.cfg.init.box_below))

    def field(self, capture: Capture) -> tuple[SplatField, ROI, Similarity]:
        to_model = working_to_model(self.to_model, capture)
        roi = capture.roi.transformed(to_model)
        return self.splat_field(roi), roi, to_model.inverse()

    # --- checkpoints and files ---------------------------------------------------------------------
    def state_dict(self, training: bool) -> dict:
        state = {**self.gaussians.state_dict(optimizers=training), "scene_scale": self.scene_scale}
        if training:
            state["densifier"] = self.densifier.state_dict()
        return state

    def load_state_dict(self, state: dict, training: bool) -> None:
        self.scene_scale = state["scene_scale"]
        self.gaussians = Gaussians({k: v.to(self.device) for k, v in state["params"].items()})
        if training:
            self.gaussians.make_optimizers(self.cfg.lr, self.scene_scale)
            for k, opt in self.gaussians.optimizers.items():
                opt.load_state_dict(state["optimizers"][k])
            self.densifier = Densifier(self.cfg.densify, self.scene_scale, self.cfg.steps)
            self.densifier.load_state_dict(state["densifier"])

    def write_extras(self, out_dir: Path) -> list[Path]:
        return [self.save_ply(Path(out_dir) / "gaussians.ply")]

    def save_ply(self, path: str | Path) -> Path:
        """The Gaussians as a standard 3DGS PLY (input world frame), readable by common splat viewers,
        with the fruit logit as an extra `fruit_logit` property."""
        g = self.gaussians
        inv = self.to_model.inverse()
        means = inv.apply_points(g.means.detach().cpu().double().numpy()).astype(np.float32)
        log_scales = (g.params["log_scales"].detach().cpu() + math.log(inv.scale)).numpy()
        rot = torch.from_numpy(inv.rotation).float()
        quats = _rotate_quats(F.normalize(g.params["quats"].detach().cpu(), dim=-1), rot).numpy()
        sh0 = g.params["sh0"].detach().cpu().reshape(len(g), 3).numpy()
        rest = g.params["sh_rest"].detach().cpu().transpose(1, 2).reshape(len(g), -1).numpy()  # channel-major, as 3DGS
        cols = {"x": means[:, 0], "y": means[:, 1], "z": means[:, 2],
                "nx": np.zeros(len(g), np.float32), "ny": np.zeros(len(g), np.float32), "nz": np.zeros(len(g), np.float32)}
        cols.update({f"f_dc_{j}": sh0[:, j] for j in range(3)})
        cols.update({f"f_rest_{j}": rest[:, j] for j in range(rest.shape[1])})
        cols["opacity"] = g.params["opacity_logits"].detach().cpu().numpy()
        cols.update({f"scale_{j}": log_scales[:, j] for j in range(3)})
        cols.update({f"rot_{j}": quats[:, j] for j in range(4)})
        cols["fruit_logit"] = g.params["fruit_logits"].detach().cpu().numpy()
        header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {len(g)}\n"
        header += "".join(f"property float {name}\n" for name in cols) + "end_header\n"
        body = np.stack([np.asarray(v, np.float32) for v in cols.values()], 1).astype("<f4").tobytes()
        write_bytes_atomic(Path(path), header.encode() + body)
        return Path(path)


def _rotate_quats(q: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """Quaternions (N, 4) wxyz of rotations R_i -> those of rot @ R_i."""
    r = Rotation.from_matrix(rot.double().numpy())
    xyzw = q[:, [1, 2, 3, 0]].double().numpy()
    out = (r * Rotation.from_quat(xyzw)).as_quat()
    return torch.from_numpy(out[:, [3, 0, 1, 2]]).float()
