"""Typed config of the semantic NeRF backend (conf/backend/nerf.yaml, nerf_big.yaml, nerf_tiny.yaml).

The network widths, the sky's logit, the outer grid's far bound and how often the TV term runs are named
constants in field.py and trainer.py. Evidence for the defaults: experiments/results/README.md."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from fruitsplat.backends.base import FitConfig
from fruitsplat.capture import Cameras
from fruitsplat.domains import (at_least, fraction, fraction_above_zero, fraction_below_one, knob, learning_rate,
                                non_negative, open_fraction, positive, zero_or_at_least)


@dataclass
class NerfConfig(FitConfig):
    name: str = "nerf"
    # the modelled box: the ROI grown by this factor sideways; its grid cells span it, so a wider box is coarser fruit
    # (1.2 vs 1.5: default apple F1 0.988 -> 0.996, experiments/results/recall.md); beyond it is the outer grid's
    box_scale: float = knob(1.2, positive("a multiple of the ROI > 0"))
    box_below: float = knob(0.5, non_negative("a share of the ROI's height >= 0"))  # ... and down by ROI heights
    density_res: int = knob(160, at_least(2))  # density grid cells per side
    color_res: int = knob(128, at_least(2))  # colour grid cells per side
    view_dependent: bool = False  # add a feature grid + MLP residual for view-dependent colour
    fruit_res: int = knob(128, at_least(2))  # fruit feature grid: cells under a fruit radius keep touching fruit apart
    init_alpha: float = knob(1e-4, open_fraction("an alpha in (0, 1)"))  # start alpha per sample step with SfM points
    init_alpha_unseeded: float = knob(1e-2, open_fraction("an alpha in (0, 1)"))  # ... and without: a faint fog
    # grid vertices next to the SfM points start at this alpha per step (0: no solid start at all)
    sfm_init_alpha: float = knob(0.5, fraction_below_one("an alpha in [0, 1) (0: no solid start)"))
    # ROI vertices where this share of their views show fruit start solid too (0: off; experiments/results/recall.md)
    mask_init_share: float = knob(0.25, fraction("a share of the views in [0, 1] (0: off)"))
    # ... and so do vertices within this many cells of them (experiments/results/recall.md) ...
    mask_init_dilate: int = knob(1, at_least(0)("an integer >= 0 (grid cells)"))
    # ... but only parts of the vote smaller than this many whole fruit (0: every part; experiments/results/recall.md)
    mask_init_grow_below: float = knob(1.0, non_negative("a number of whole fruit >= 0 (0: every part grows)"))
    # fewer SfM points inside the ROI (all on the ground, say): start from fog instead
    sfm_init_min_points: int = knob(1000, at_least(0))
    # a fog start condenses once, after this share of the fit (0: never; experiments/results/photos_sfm.md)
    fog_condense_at: float = knob(0.125, fraction_below_one("a share of the fit in [0, 1) (0: never)"))
    samples_per_ray: int = knob(96, at_least(2))  # stratified samples between the ray's box entry and exit
    rays_per_step: int = knob(2048, at_least(1))  # at least, and steps too: larger views get more of both (ray_passes)
    steps: int = knob(1200, at_least(0))
    # the fit draws each training pixel at least this often (planned_rays; 0: steps and rays as given)
    ray_passes: float = knob(0.4, non_negative("passes >= 0 (0: backend.steps and rays_per_step as given)"))
    lr_grid: float = knob(0.1, learning_rate)
    lr_mlp: float = knob(1e-3, learning_rate)
    lr_decay: float = knob(0.1, fraction_above_zero("a final share of the learning rate in (0, 1]"))
    occupancy_res: int = knob(64, at_least(2))
    occupancy_every: int = knob(50, at_least(1))  # steps between occupancy-grid refreshes
    occupancy_warmup: int = knob(200, at_least(0))  # every cell counts as occupied before this step
    # a cell is empty where a cell-long step through it has a lower alpha
    occupancy_threshold: float = knob(1e-2, open_fraction("an opacity in (0, 1)"))
    # samples behind this much opacity are not shaded (0 turns the pre-pass off)
    min_transmittance: float = knob(1e-3, open_fraction("a transmittance in (0, 1)"))
    weight_threshold: float = knob(1e-4, fraction("a weight in [0, 1]"))  # the MLP heads run only above this weight
    fruit_weight: float = knob(1.0, non_negative("a weight >= 0"))  # BCE weight
    distortion_weight: float = knob(0.001, non_negative("a weight >= 0"))
    tv_weight: float = knob(1e-5, non_negative("a weight >= 0"))  # total variation on the density grid
    # grid cells per side of the contracted world outside the box (ground, neighbours); 0: sky MLP only
    outer_res: int = knob(64, zero_or_at_least(2)("an integer >= 2, or 0 (no outer grid)"))
    outer_samples: int = knob(24, at_least(0))  # samples per ray beyond the box (from the camera for rays that miss it)
    chunk_rays: int = knob(4096, at_least(1))  # rays per chunk when rendering full images
    chunk_points: int = knob(262144, at_least(1))  # points per chunk in query()
    # uniform rays: half of them near fruit cost the default apple F1 (experiments/results/recall.md)
    fruit_share: float = knob(0.0, fraction)


def planned_rays(cfg: NerfConfig, cameras: Cameras) -> NerfConfig:
    """cfg with the steps and rays per step a fit on the training views `cameras` runs: as configured, or both
    grown by the square root of the shortfall where they would draw each pixel fewer than cfg.ray_passes times.

    Rays drawn uniformly land on a fruit in proportion to its share of the image area, so at 512² the configured
    rays find each fruit pixel a quarter as often as at 256², and a fruit seen in a few views is barely trained.
    A step's cost is mostly the grids' update, so twice the rays cost 1.2-1.5x the fit and twice the steps 2x, but
    twice the steps found more of the seed-0 plum at 512² than twice the rays did (experiments/results/recall.md):
    the shortfall is split evenly between them. A fit of no steps stays one."""
    if cfg.ray_passes <= 0 or cfg.steps <= 0 or len(cameras) == 0:
        return cfg
    passes = cfg.steps * cfg.rays_per_step / (len(cameras) * cameras.height * cameras.width)
    if passes >= cfg.ray_passes:
        return cfg
    grow = math.sqrt(cfg.ray_passes / passes)
    return replace(cfg, steps=math.ceil(cfg.steps * grow), rays_per_step=math.ceil(cfg.rays_per_step * grow))
