"""Typed config of the semantic Gaussian splatting backend (conf/backend/splat.yaml, splat_big.yaml).

Lengths are in the model frame (the ROI's largest half-extent is 1), pixels where marked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from fruitsplat.backends.base import FitConfig, ScheduleStage
from fruitsplat.backends.splat.rasterize import RasterSettings


@dataclass
class InitConfig:
    """Where the Gaussians start: at the SfM points, topped up with random ones in the ROI where SfM found
    little on the tree (foliage in small photos often gives no stable features: every point is on the ground)."""

    n_box: int = 6000  # at least this many Gaussians start inside the ROI: random ones make up what the SfM points lack
    box_scale: float = 1.5  # the box is the ROI grown by this factor sideways ...
    box_below: float = 0.5  # ... and down by this many ROI heights (the ground under the tree)
    n_background: int = 3000  # Gaussians on a sphere around the scene for sky and far ground
    background_radius: float = 3.0  # sphere radius in multiples of the farthest camera's distance from the ROI centre
    opacity: float = 0.1
    scale_neighbours: int = 3  # initial scale = mean distance to this many nearest neighbours
    colour_views: int = 8  # initial colour = mean of the pixels the Gaussian projects to in this many views
    # Gaussians also start on a grid of one fruit radius (measured from the masks) over the ROI, where at least this
    # share of a grid point's views see fruit and no other Gaussian starts within a grid step: the fruit that SfM
    # found no features on (0: off). The NeRF's backend.mask_init_share, the same vote (recall.md).
    mask_init_share: float = 0.25


@dataclass
class LearningRates:
    """Adam step sizes; `means` is multiplied by the scene scale and decays to means * means_final."""

    means: float = 1.6e-4
    means_final: float = 0.01
    scales: float = 5e-3
    quats: float = 1e-3
    opacities: float = 5e-2
    sh0: float = 2.5e-3
    sh_rest: float = 1.25e-4
    fruit: float = 5e-2


@dataclass
class DensifyConfig:
    """gsplat's default strategy (grow where the screen-space gradient is high, prune faint and huge
    Gaussians, reset opacity now and then) under a hard cap on the number of Gaussians."""

    start: int = 200  # first refinement step
    stop_fraction: float = 0.7  # no refinement after this fraction of the steps
    every: int = 100
    grad_threshold: float = 2e-4  # mean |d loss / d mean2d| in normalised device units (gsplat's)
    small_scale: float = 0.01  # Gaussians below this fraction of the scene scale are cloned, larger ones split
    prune_opacity: float = 0.005
    prune_scale: float = 0.1  # after the first opacity reset, Gaussians larger than this × scene scale are pruned
    # steps between opacity resets (0: never). A 1,500-step fit stops refining at step 1,050, before any reset; a
    # longer one (planned_steps) would reset once mid-fit and keep the lower held-out PSNR and fruit IoU of a field
    # that had to relearn every opacity, at about the same F1 (mango -0.01 without it, the rest -0.002 to +0.008:
    # experiments/results/recall.md), so the CPU fits never reset
    reset_every: int = 0
    reset_opacity: float = 0.01
    max_gaussians: int = 30000  # cap on the screen-space growth: keeps the CPU step time predictable
    # max_gaussians holds for views of this many pixels on a side (the square root of width × height, at the last
    # stage's scale); larger views raise it in proportion to their side, since the fruit edges a fit must resolve
    # lengthen with it (0: never raised). At 512² the mango's cap binds early: twice the cap found 68 more mangos
    # (seed 0) at 1.1× the fit (experiments/results/recall.md); the 256² fits keep the cap and are the fits they were.
    cap_side: int = 256
    # The fruit channel trains on detached geometry, so its error never reaches the screen-space gradient above.
    # A Gaussian across a fruit's edge is pulled both ways by the masks of the views that see it: the sum of its
    # fruit-logit gradients is under `fruit_agreement` times the sum of their sizes, while those sizes (per view)
    # are above the median. Such Gaussians get up to `fruit_room` of the growth each refinement (0: none).
    fruit_agreement: float = 0.5
    fruit_room: float = 0.5
    # On the dense trees the cap binds early (mango, seed 0: from step 300 of 1,500, with ~8,000 contested Gaussians
    # waiting at every later refinement, 1.1 fruit Gaussians per mango against 7.8 per apple), so contested Gaussians
    # may grow past max_gaussians, by at most this fraction of it; the screen-space growth stays under the cap
    # (0: none). The hard cap on the number of Gaussians is max_gaussians * (1 + fruit_overflow).
    fruit_overflow: float = 0.5
    # ... and by at most this many per contested Gaussian waiting when the cap first binds (~4 per fruit on apple and
    # mango alike), so a tree with few fruit costs little more than the cap. 3: each may be split twice more.
    overflow_per_edge: float = 3.0


@dataclass
class SplatConfig(FitConfig):
    export_only: ClassVar[tuple[str, ...]] = ("query_cutoff", "query_chunk", "query_cell_scale", "query_max_cells",
                                              "query_level_factor", "query_kernel")
    fit_neutral: ClassVar[tuple[str, ...]] = (*FitConfig.fit_neutral, "raster.kernel")

    name: str = "splat"
    steps: int = 1500  # at least: views larger than the default 256² get more (full_res_passes)
    sh_degree: int = 0  # spherical harmonics degree of the colour (0: view-independent)
    sh_every: int = 1000  # one more SH degree every this many steps, up to sh_degree
    init: InitConfig = field(default_factory=InitConfig)
    lr: LearningRates = field(default_factory=LearningRates)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    raster: RasterSettings = field(default_factory=RasterSettings)
    # every stage crops to 128 px, so a step costs the same at any image size (at 256², 1/4 and 1/2 are whole views)
    schedule: list[ScheduleStage] = field(default_factory=lambda: [ScheduleStage(0.0, 4, 128), ScheduleStage(0.3, 2, 128),
                                                                   ScheduleStage(0.6, 1, 128)])
    # at 256² the last stage draws each pixel 1.7 times in its 600 steps; at 512² it would draw a quarter as often,
    # and a mango seen in 15-25 of 100 views was then found 1 time in 3 (seed 0, paper capture: plum F1 0.89 ->
    # 0.94 with the 3,600 steps this plans, mango 0.73 -> 0.80 with 3,000)
    full_res_passes: float = 1.0
    ssim_weight: float = 0.2  # loss = (1 - w)·L1 + w·(1 - SSIM) + fruit_weight·BCE
    ssim_window: int = 11
    fruit_weight: float = 0.5
    background: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # colour where no Gaussian covers a pixel
    eval_every: int = 1000
    checkpoint_every: int = 1000
    query_cutoff: float = 3.0  # the field view evaluates a Gaussian within this many standard deviations
    query_chunk: int = 4_000_000  # (point, Gaussian) pairs per chunk in query()
    # the grids that find a point's Gaussians; measured on a trained apple model, 400k export points:
    # (cell 0.5, 64 cells, factor 4) tested 39 pairs per point for 2.6 inside, (0.25, 512, 3) queries 2-2.7x faster
    query_cell_scale: float = 0.25  # finest lookup cell / the median Gaussian's box width: smaller tests fewer pairs
    query_max_cells: int = 512  # a Gaussian is listed on the finest lookup level where its box meets at most this many cells
    query_level_factor: int = 3  # cell size ratio between lookup levels
    # the query on CPU tensors: "auto" = the compiled kernel (kernels/field.c) where a C compiler builds it, else the
    # pure-torch path; "torch" = always the pure-torch path (the reference); "c" = the kernel or an error
    query_kernel: str = "auto"
