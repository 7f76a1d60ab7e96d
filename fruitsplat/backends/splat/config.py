"""Typed config of the semantic Gaussian splatting backend (conf/backend/splat.yaml, splat_big.yaml, splat_tiny.yaml).

Lengths are in the model frame (the ROI's largest half-extent is 1), pixels where marked. The rasterizer's
numerical limits and the field query's lookup grids are named constants beside their code (`RasterSettings`,
`FieldSettings`): no capture needs them changed. Evidence for the defaults: experiments/results/README.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fruitsplat.backends.base import FitConfig, ScheduleStage
from fruitsplat.domains import at_least, fraction, int_between, knob, learning_rate, non_negative, open_fraction, positive


@dataclass
class InitConfig:
    """Where the Gaussians start: at the SfM points, topped up with random ones in the ROI where SfM found
    little on the tree (foliage in small photos often gives no stable features: every point is on the ground)."""

    n_box: int = knob(6000, at_least(1))  # at least this many Gaussians start inside the ROI
    box_scale: float = knob(1.5, positive("a multiple of the ROI > 0"))  # the start box: the ROI grown sideways ...
    box_below: float = knob(0.5, non_negative("a share of the ROI's height >= 0"))  # ... and down by ROI heights
    # Gaussians on a sphere around the scene for sky and far ground (BACKGROUND_RADIUS in trainer.py)
    n_background: int = knob(3000, at_least(0))
    colour_views: int = knob(8, at_least(1))  # initial colour = mean of the pixels it projects to in this many views
    # Gaussians also start on a fruit-radius grid where this share of a point's views see fruit (0: off); the
    # NeRF's backend.mask_init_share is the same vote (experiments/results/recall.md)
    mask_init_share: float = knob(0.25, fraction("a share of the views in [0, 1] (0: off)"))


@dataclass
class LearningRates:
    """Adam step sizes; `means` is multiplied by the scene scale and decays to means * means_final."""

    means: float = knob(1.6e-4, learning_rate)
    means_final: float = knob(0.01, learning_rate)
    scales: float = knob(5e-3, learning_rate)
    quats: float = knob(1e-3, learning_rate)
    opacities: float = knob(5e-2, learning_rate)
    sh0: float = knob(2.5e-3, learning_rate)
    sh_rest: float = knob(1.25e-4, learning_rate)
    fruit: float = knob(5e-2, learning_rate)


@dataclass
class DensifyConfig:
    """gsplat's default strategy (grow where the screen-space gradient is high, prune faint and huge
    Gaussians, reset opacity now and then) under a hard cap on the number of Gaussians."""

    start: int = knob(200, at_least(0))  # first refinement step
    stop_fraction: float = knob(0.7, fraction("a fraction of the steps in [0, 1]"))  # no refinement after this
    every: int = knob(100, at_least(1))
    grad_threshold: float = knob(2e-4, positive("a gradient > 0"))  # mean |d loss / d mean2d|, NDC units (gsplat's)
    small_scale: float = knob(0.01, positive("a share of the scene > 0"))  # below: cloned, above: split
    prune_opacity: float = knob(0.005, fraction("an opacity in [0, 1]"))
    # after the first opacity reset, Gaussians larger than this × the scene scale are pruned
    prune_scale: float = knob(0.1, positive("a share of the scene > 0"))
    # steps between opacity resets (0: never); the CPU fits stop refining before one (experiments/results/recall.md)
    reset_every: int = knob(0, at_least(0)("an integer >= 0 (0: never)"))
    reset_opacity: float = knob(0.01, open_fraction("an opacity in (0, 1)"))
    max_gaussians: int = knob(30000, at_least(1))  # cap on the screen-space growth: a predictable CPU step
    # the cap holds for views of this side (sqrt(width × height)); larger views raise it in proportion (0: never)
    cap_side: int = knob(256, at_least(0)("pixels >= 0 (0: max_gaussians at any image size)"))
    # a Gaussian across a fruit edge, pulled both ways by the views' masks (|sum of fruit gradients| under this
    # share of the sum of their sizes), is "contested" ...
    fruit_agreement: float = knob(0.5, fraction)
    fruit_room: float = knob(0.5, fraction)  # ... and contested ones get up to this share of each refinement's growth
    # contested Gaussians may grow past max_gaussians by this share of it (experiments/results/recall.md) ...
    fruit_overflow: float = knob(0.5, non_negative("a fraction of max_gaussians >= 0"))
    # ... and by at most this many per contested Gaussian waiting when the cap first binds
    overflow_per_edge: float = knob(3.0, non_negative("a number of Gaussians >= 0"))


@dataclass
class SplatConfig(FitConfig):
    name: str = "splat"
    steps: int = knob(1500, at_least(0))  # at least: views larger than the default 256² get more (full_res_passes)
    sh_degree: int = knob(0, int_between(0, 3))  # spherical harmonics degree of the colour (0: view-independent)
    init: InitConfig = field(default_factory=InitConfig)
    lr: LearningRates = field(default_factory=LearningRates)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    # every stage crops to 128 px, so a step costs the same at any image size (at 256², 1/4 and 1/2 are whole views)
    schedule: list[ScheduleStage] = field(default_factory=lambda: [ScheduleStage(0.0, 4, 128), ScheduleStage(0.3, 2, 128),
                                                                   ScheduleStage(0.6, 1, 128)])
    # the last stage draws each pixel at least this often: larger views get more steps (experiments/results/recall.md)
    full_res_passes: float = knob(1.0, non_negative("passes >= 0 (0: backend.steps as given)"))
    # loss = (1 - w)·L1 + w·(1 - SSIM over SSIM_WINDOW px) + fruit_weight·BCE
    ssim_weight: float = knob(0.2, fraction("a weight in [0, 1]"))
    fruit_weight: float = knob(0.5, non_negative("a weight >= 0"))
    # colour where no Gaussian covers a pixel
    background: list[float] = knob(factory=lambda: [0.0, 0.0, 0.0], items=fraction("RGB in [0, 1]"))
    eval_every: int = knob(1000, at_least(0)("an integer >= 0 (0: only at the end)"))
    checkpoint_every: int = knob(1000, at_least(0)("an integer >= 0 (0: never)"))
