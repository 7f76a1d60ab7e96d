"""Typed config of the semantic NeRF backend (conf/backend/nerf.yaml, nerf_big.yaml)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

from fruitsplat.backends.base import FitConfig
from fruitsplat.capture import Cameras


@dataclass
class NerfConfig(FitConfig):
    fit_neutral: ClassVar[tuple[str, ...]] = (*FitConfig.fit_neutral, "grid_kernel")

    name: str = "nerf"
    # the modelled box is the ROI grown by this factor sideways (leaves around it) ... Its grids' cells span the
    # box, so a wider margin is coarser fruit: at 1.5 the paper capture's plums (radius 2 cm) sat in 2.4 cm cells
    # and touching ones merged (seed 0: F1 0.958, merged 45); at 1.2, 2.0 cm cells count 0.980 (merged 22), and
    # the default apple 0.988 -> 0.996 in the same fit time (experiments/results/recall.md). What lies beyond the
    # box is the outer grid's
    box_scale: float = 1.2
    box_below: float = 0.5  # ... and down by this many ROI heights, so the ground under the tree is modelled
    density_res: int = 160  # density grid cells per side
    color_res: int = 128  # colour grid cells per side
    view_dependent: bool = False  # add a feature grid + MLP residual for view-dependent colour
    color_channels: int = 12  # feature grid channels (view_dependent only)
    fruit_res: int = 128  # dedicated fruit feature grid: cells smaller than a fruit radius keep touching fruit apart
    fruit_channels: int = 4
    hidden: int = 64  # colour MLP width (view_dependent only)
    fruit_hidden: int = 32
    init_alpha: float = 1e-4  # alpha of one sample step at initialisation when SfM points seed the grid: nearly empty
    init_alpha_unseeded: float = 1e-2  # ... and without SfM points: a faint fog that gradients can shape
    # > 0: grid vertices next to the capture's SfM points start at this alpha per step (0: no solid start at all,
    # neither from the SfM points nor from the fruit views below)
    sfm_init_alpha: float = 0.5
    sfm_init_dilate: int = 1  # ... and so do vertices within this many cells of them
    # > 0: grid vertices in the ROI where at least this share of the views that see them show fruit start solid too
    # (at sfm_init_alpha; backends.relevance.fruit_view_share). Fruit far from every SfM point otherwise stay
    # empty: a ray through a transparent start never trains the colour there, and a fog start does not condense
    # within the fit. A quarter of the views is 4.5x the mean mask coverage; on the seed-0 paper mango it passes
    # 48 % of the never-dense mangos' centres and 0.13 % of the ROI two radii from any fruit (recall.md)
    mask_init_share: float = 0.25
    # ... and so do vertices within this many cells of them. The vote passes vertices inside a fruit, while the rays
    # that see a hidden one end on its visible surface, up to a cell farther out: with 1 the seed-0 paper mango's
    # fruit never made dense fall 275 -> 162 (F1 0.720 -> 0.779, recall.md) ...
    mask_init_dilate: int = 1
    # ... but only the connected parts of the vote's vertices smaller than this many whole fruit (balls of the masks'
    # whole-fruit radius, backends.relevance.fruit_model_radius; 0: every part). A part smaller than a fruit is one
    # the vote saw in part; a well-seen fruit's part already reaches its surface and, grown, starts a cell too fat:
    # growing every part counted apples twice and fused plums (default apple F1 0.993 -> 0.963, plum 0.947 -> 0.932),
    # growing the small ones left them at 0.991 and 0.949
    mask_init_grow_below: float = 1.0
    sfm_init_min_points: int = 1000  # fewer SfM points inside the ROI (all on the ground, say): start from fog instead
    # A fog start condenses once, after this share of the fit (0: never): vertices whose alpha per sample step is
    # still under fog_condense_ratio times the fog's start are emptied to init_alpha, the seeded start's near-empty.
    # Left alone the fog stays where it began (median vertex 0.92 of its start on the lemon photos) and every ray
    # shades it, so a step costs 2-3x a seeded one; by an eighth of the fit what the photos need has grown out of
    # it (14-17 % of the vertices), and the rest of the fit runs as from a seeded start: the photo lemon, plum and
    # apple count 0.994, 0.979, 0.993 (0.989, 0.981, 0.984 without) in 0.68x, 0.61x, 0.91x the fit; a quarter
    # counted 0.992, 0.980, 0.989 in 0.75x, 0.71x, 0.94x (experiments/results/photos_sfm.md, "The fog start
    # condensed" and "Condensing at an eighth of the fit")
    fog_condense_at: float = 0.125
    fog_condense_ratio: float = 2.0
    samples_per_ray: int = 96  # stratified samples between the ray's box entry and exit
    rays_per_step: int = 2048  # at least, and steps too: larger views get more of both (ray_passes)
    steps: int = 1200
    # the fit draws each training pixel at least this often (planned_rays): 2,048 rays x 1,200 steps draw the
    # default capture's 90 training views of 256² 0.42 times each, so it runs as configured
    ray_passes: float = 0.4
    lr_grid: float = 0.1
    lr_mlp: float = 1e-3
    lr_decay: float = 0.1  # learning rates fall by this factor over training
    occupancy_res: int = 64
    occupancy_every: int = 50  # steps between occupancy-grid refreshes
    occupancy_warmup: int = 200  # every cell counts as occupied before this step
    occupancy_threshold: float = 1e-2  # a cell is empty where a cell-long step through it has a lower alpha
    min_transmittance: float = 1e-3  # samples behind this much opacity are not shaded (0 turns the pre-pass off)
    weight_threshold: float = 1e-4  # the MLP heads run only where the weight exceeds this
    fruit_weight: float = 1.0  # BCE weight
    distortion_weight: float = 0.001
    tv_weight: float = 1e-5  # total variation on the density grid (every tv_every steps)
    tv_every: int = 4
    outer_res: int = 64  # grid cells per side of the contracted world outside the box (ground, neighbours); 0: sky MLP only
    outer_samples: int = 24  # samples per ray beyond the box (from the camera for rays that miss it)
    outer_far: float = 200.0  # the farthest outer sample, in model units (ROI half-extents)
    background_logit: float = -8.0  # the world outside the box is never fruit
    chunk_rays: int = 4096  # rays per chunk when rendering full images
    chunk_points: int = 262144  # points per chunk in query()
    # uniform rays: on the default apple tree, half of them near fruit cost F1 (0.910 -> 0.895; more merged pairs,
    # fruit probability bleeding onto the crown's inside), experiments/results/recall.md
    fruit_share: float = 0.0
    # grid lookups on CPU: "auto" = compiled (kernels/grid.c) where a C compiler builds it, "torch", "c" (or an error)
    grid_kernel: str = "auto"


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
