"""Capture -> trained NerfField: the model frame, ray batches, one training step, rendering, checkpoint state.

The model frame puts the ROI's centre at the origin and its largest half-extent at 1; the capture's
`to_input` keeps the way back, so exports land in the input world frame.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch.profiler import record_function

from fruitsplat.backends.base import (Backend, ScheduleStage, model_frame_of, modelled_box, psnr, register_backend,
                                     working_to_model)
from fruitsplat.backends.loop import LOG_EVERY
from fruitsplat.backends.nerf.config import NerfConfig, planned_rays
from fruitsplat.backends.nerf.field import NerfField
from fruitsplat.backends.relevance import fruit_grid_points, fruit_model_radius, fruit_relevance
from fruitsplat.capture import ROI, Cameras, Capture
from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity

log = logging.getLogger(__name__)

SFM_INIT_DILATE = 1  # grid vertices within this many cells of an SfM point start solid with it: a point is on a surface
# when the fog condenses, vertices under this multiple of the fog's start alpha are emptied: they never grew
FOG_CONDENSE_RATIO = 2.0
TV_EVERY = 4  # steps between total-variation terms: the density grid's TV costs a pass over the whole grid


def fog_start_reason(capture: Capture) -> str:
    """Why the NeRF starts from fog, in words: how many of the capture's SfM points lie in its ROI."""
    if capture.points is None or not len(capture.points):
        return "the capture has no SfM points"
    inside = int(capture.roi.contains(capture.points).sum())
    return f"{inside} of the capture's {len(capture.points)} SfM points lie in the ROI"


def capture_rays(cameras: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """All pixel rays of all views, (N*H*W, 3) origins and directions, float32."""
    o, d = zip(*(cameras.rays(i) for i in range(len(cameras))))
    return torch.from_numpy(np.concatenate(o)).float(), torch.from_numpy(np.concatenate(d)).float()


@register_backend("nerf")
class NerfBackend(Backend):
    """Semantic NeRF: density, colour and fruit grids trained on random rays of all views."""

    config_type = NerfConfig
    nan_hint = "lower backend.lr_grid"

    def __init__(self, cfg: NerfConfig | None = None, device: str | torch.device = "cpu"):
        super().__init__(cfg, device)
        self.nerf: NerfField | None = None
        self.occupancy: torch.Tensor | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.fog_empty_alpha: float | None = None  # set where the density starts as fog: see cfg.fog_condense_at

    # --- set-up --------------------------------------------------------------------------------
    def plan(self, cameras: Cameras) -> NerfConfig:
        return planned_rays(self.cfg, cameras)

    def build(self, capture: Capture, generator: torch.Generator) -> None:
        cfg = self.cfg
        if any(stage.crop or stage.downscale != 1 for stage in cfg.schedule):
            raise ConfigError("backend.schedule: the NeRF samples rays of the full-resolution views; "
                              "keep one stage with downscale 1 and crop 0")
        seeded = (cfg.sfm_init_alpha > 0 and capture.points is not None
                  and int(capture.roi.contains(capture.points).sum()) >= cfg.sfm_init_min_points)
        self.fog_empty_alpha = None if seeded else cfg.init_alpha  # what the fog left at fog_condense_at becomes
        if not seeded:  # nothing marks where matter is: start from fog (the saved config keeps the choice)
            self.cfg = cfg = dataclasses.replace(cfg, init_alpha=cfg.init_alpha_unseeded)
            if cfg.sfm_init_alpha > 0:
                warnings.warn(f"nerf: {fog_start_reason(capture)}, fewer than backend.sfm_init_min_points="
                              f"{cfg.sfm_init_min_points}: the density starts as fog, and each training step costs "
                              "two to three times as much as with points on the tree", stacklevel=2)
        self.to_model = model_frame_of(capture)
        to_model = working_to_model(self.to_model, capture)
        self._new_field(capture.roi.transformed(to_model))
        if seeded:
            pts = torch.from_numpy(to_model.apply_points(capture.points)).float()
            self.nerf.seed_density(pts, cfg.sfm_init_alpha, SFM_INIT_DILATE)
        if cfg.mask_init_share > 0 and cfg.sfm_init_alpha > 0 and capture.masks is not None:
            model_cap = capture.transformed(to_model)
            self.nerf.seed_density(self._fruit_vertices(model_cap), cfg.sfm_init_alpha, cfg.mask_init_dilate,
                                   self._fruit_vertex_count(model_cap) * cfg.mask_init_grow_below)
        self.optimizer = self._optimizer()

    def _fruit_vertices(self, model_cap: Capture) -> torch.Tensor:
        """(K, 3) model-frame density-grid vertices in the ROI that cfg.mask_init_share of their views see as fruit."""
        f, r = self.nerf, self.cfg.density_res
        lo, hi = (np.asarray(v, np.float64) for v in (model_cap.roi.lo, model_cap.roi.hi))
        box_lo, box_hi = f.box_lo.double().numpy(), f.box_hi.double().numpy()
        axes = [box_lo[a] + (box_hi[a] - box_lo[a]) * np.arange(r) / (r - 1) for a in range(3)]
        axes = [x[(x >= lo[a]) & (x <= hi[a])] for a, x in enumerate(axes)]
        return torch.from_numpy(fruit_grid_points(model_cap.cameras, model_cap.masks, axes,
                                                  self.cfg.mask_init_share)).float()

    def _fruit_vertex_count(self, model_cap: Capture) -> float:
        """The density-grid vertices in a ball of the masks' whole-fruit radius (0 when the masks show none)."""
        radius = fruit_model_radius(model_cap.cameras, model_cap.masks, model_cap.roi.centre)
        if radius is None:
            return 0.0
        spacing = (self.nerf.box_hi - self.nerf.box_lo).double().cpu().numpy() / (self.cfg.density_res - 1)
        return 4 / 3 * math.pi * radius ** 3 / float(np.prod(spacing))

    def _new_field(self, roi: ROI) -> None:
        lo, hi = (torch.from_numpy(v) for v in modelled_box(roi, self.cfg.box_scale, self.cfg.box_below))
        self.nerf = NerfField(self.cfg, lo, hi).to(self.device)

    def _optimizer(self) -> torch.optim.Optimizer:
        f = self.nerf
        grids = [f.density.table, f.base_rgb.table, f.fruit.table] + ([f.color.table] if f.feat_channels else []) \
            + ([f.outer_density.table, f.outer_rgb.table] if self.cfg.outer_res else [])
        heads = (f.color_mlp, f.fruit_mlp, f.background) if f.feat_channels else (f.fruit_mlp, f.background)
        mlps = [p for m in heads for p in m.parameters()]
        groups = [{"params": grids, "lr": self.cfg.lr_grid}, {"params": mlps, "lr": self.cfg.lr_mlp}]
        try:  # fused Adam is ~5x faster on CPU for grids of millions of parameters
            return torch.optim.Adam(groups, betas=(0.9, 0.99), fused=True)
        except (RuntimeError, TypeError):
            return torch.optim.Adam(groups, betas=(0.9, 0.99))

    def prepare(self, capture: Capture) -> None:
        model_cap = capture.transformed(working_to_model(self.to_model, capture))
        self.origins, self.dirs = capture_rays(model_cap.cameras)
        self.colours = torch.from_numpy(model_cap.float_images().reshape(-1, 3))
        self.targets = None if capture.masks is None else torch.from_numpy(capture.masks.reshape(-1)).float()
        near = None if capture.masks is None else fruit_relevance(capture.masks, self.cfg.fruit_dilate_radii)
        self.near_fruit = None if near is None else torch.from_numpy(np.flatnonzero(near.reshape(-1)))

    def learning_rates(self) -> list[tuple[dict, float]]:
        return [(group, self.cfg.lr_decay) for group in self.optimizer.param_groups]

    # --- training ------------------------------------------------------------------------------
    def train_step(self, step: int, stage: ScheduleStage, generator: torch.Generator) -> dict[str, float]:
        cfg, f = self.cfg, self.nerf
        fog = self.fog_empty_alpha is not None and cfg.fog_condense_at > 0
        if fog and step == int(cfg.fog_condense_at * cfg.steps):
            kept = f.condense_fog(FOG_CONDENSE_RATIO * cfg.init_alpha, self.fog_empty_alpha)
            log.info("nerf: the fog start condensed at step %d: %.1f %% of the density vertices kept", step,
                     100 * kept / len(f.density.table))
        if step >= cfg.occupancy_warmup and (step - cfg.occupancy_warmup) % cfg.occupancy_every == 0:
            with record_function("fs/occupancy"):
                self.occupancy = f.occupancy_grid()
        t0 = time.perf_counter()
        with record_function("fs/sample_rays"):
            idx = self._sample_rays(generator)
            o, d, c = (t[idx].to(self.device) for t in (self.origins, self.dirs, self.colours))
        t1 = time.perf_counter()
        with record_function("fs/render"):
            out = f.render(o, d, self.occupancy, randomise=True, generator=generator)
        with record_function("fs/loss"):
            loss = F.mse_loss(out["rgb"], c)
            if self.targets is not None:
                m = self.targets[idx].to(self.device)
                loss = loss + cfg.fruit_weight * F.binary_cross_entropy_with_logits(out["fruit_logit"], m)
            loss = loss + cfg.distortion_weight * out["distortion"].mean()
            if cfg.tv_weight > 0 and step % TV_EVERY == 0:
                loss = loss + cfg.tv_weight * f.density.total_variation()
        t2 = time.perf_counter()
        with record_function("fs/backward"):
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with record_function("fs/optimizer"):
            self.optimizer.step()
        t3 = time.perf_counter()
        logs = {"loss": float(loss.detach()), "seconds/sampling": t1 - t0, "seconds/forward": t2 - t1,
                "seconds/backward": t3 - t2}
        if step % LOG_EVERY == 0:
            logs["psnr"] = psnr(out["rgb"].detach(), c)
        return logs

    def _sample_rays(self, generator: torch.Generator) -> torch.Tensor:
        """(rays_per_step,) ray indices: fruit_share of them among the pixels near fruit, the rest uniform."""
        n = self.cfg.rays_per_step
        near = self.near_fruit
        n_near = int(round(self.cfg.fruit_share * n)) if near is not None and len(near) else 0
        idx = torch.randint(len(self.origins), (n - n_near,), generator=generator)
        if not n_near:
            return idx
        return torch.cat([idx, near[torch.randint(len(near), (n_near,), generator=generator)]])

    def finish(self) -> None:
        self.occupancy = self.nerf.occupancy_grid()

    # --- rendering and evaluation --------------------------------------------------------------
    @torch.no_grad()
    def render(self, cameras: Cameras, i: int, world: bool = True) -> dict[str, np.ndarray]:
        """One view -> rgb (H, W, 3), fruit (H, W) probability, depth (H, W) in world units, alpha (H, W).

        `cameras` are in the input world frame (world=True) or already in the model frame."""
        cams = cameras.transformed(self.to_model) if world else cameras
        o, d = (torch.from_numpy(a).float() for a in cams.rays(i))
        parts = [self.nerf.render(oc.to(self.device), dc.to(self.device), self.occupancy, randomise=False)
                 for oc, dc in zip(o.split(self.cfg.chunk_rays), d.split(self.cfg.chunk_rays))]
        h, w = cams.height, cams.width
        out = {k: torch.cat([p[k] for p in parts]).cpu().numpy() for k in ("rgb", "fruit_prob", "depth", "alpha")}
        z = out["depth"] * (d.numpy() @ cams.forward[i])  # distance along the unit ray -> along the optical axis
        return {"rgb": out["rgb"].reshape(h, w, 3), "fruit": out["fruit_prob"].reshape(h, w),
                "depth": z.reshape(h, w) / self.to_model.scale, "alpha": out["alpha"].reshape(h, w)}

    # --- the Field the exporter samples --------------------------------------------------------
    def modelled_roi(self, roi: ROI) -> ROI:
        """The density grid's box: the ROI grown by box_scale sideways and box_below down."""
        return ROI(*modelled_box(roi, self.cfg.box_scale, self.cfg.box_below))

    def field(self, capture: Capture) -> tuple[NerfField, ROI, Similarity]:
        to_model = working_to_model(self.to_model, capture)
        return self.nerf, capture.roi.transformed(to_model), to_model.inverse()

    # --- checkpoints ---------------------------------------------------------------------------
    def state_dict(self, training: bool) -> dict:
        state = {"field": self.nerf.state_dict(), "occupancy": self.occupancy, "fog_empty_alpha": self.fog_empty_alpha}
        if training:
            state["optimizer"] = self.optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict, training: bool) -> None:
        fields = state["field"]
        self.nerf = NerfField(self.cfg, fields["box_lo"].cpu(), fields["box_hi"].cpu()).to(self.device)
        self.nerf.load_state_dict(fields)
        self.occupancy = state["occupancy"]
        self.fog_empty_alpha = state.get("fog_empty_alpha")
        if training:
            self.optimizer = self._optimizer()
            self.optimizer.load_state_dict(state["optimizer"])
