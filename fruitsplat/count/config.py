"""Typed configs of the counter (conf/count/*.yaml) and of the fruit's size and template (conf/fruit/*.yaml).

Every length of the cascade is a multiple of the fruit radius r or of the export voxel size v, so one
physical number sets them all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import List, Optional

from fruitsplat.cloud import Fill
from fruitsplat.domains import at_least, fraction, knob, non_negative, positive
from fruitsplat.segment.config import HsvRange
from fruitsplat.size import SizeOptions


class InstanceSource(str, Enum):
    """Where the count reads which fruit each view shows, to decide how many fruit a cluster holds."""

    auto = "auto"  # the dataset's per-view instance maps where it has them (fruitsplat-synth writes them), else masks
    files = "files"  # the dataset's instance maps, an error where a view has none
    masks = "masks"  # ids cut from the views' fruit masks (segment.instances), an error where the capture has none
    none = "none"  # the shape alone


class VolumeMeasure(str, Enum):
    voxels = "voxels"  # occupied voxels of edge VOLUME_VOXEL_RADII * r (count/cascade.py)
    hull = "hull"  # convex hull volume


@dataclass
class FruitConfig:
    """The fruit being counted. radius null: taken from the dataset (synthetic scenes) or estimated from the cloud."""

    name: str = "apple"
    shape: str = "sphere"  # sphere | ellipsoid | pear
    # long semi-axis, input-frame units; null: the dataset's, else measured
    radius: Optional[float] = knob(None, positive("a length > 0 in the input frame's units, or null to measure it"))
    # long diameter in metres, a hint that makes outputs metric (input frame in metres)
    size_m: Optional[float] = knob(None, positive("the fruit's long diameter in metres (> 0), or null"))
    estimate: SizeOptions = field(default_factory=SizeOptions)  # measuring the radius from masks and depths
    # semi-axes relative to radius
    axes: List[float] = knob(factory=lambda: [1.0, 1.0, 1.0], items=positive("relative semi-axes > 0"))
    size_spread: float = knob(0.2, fraction)  # expected relative size variation between fruit
    template_ply: Optional[str] = None  # a fruit scan (PLY, any scale: normalised to `radius`) instead of `shape`
    fill: Fill = Fill.auto  # shells or solids in the exported cloud (auto: what the field makes); templates match
    prompt: str = "apple"  # text prompt of open-vocabulary segmenters: a singular noun (the paper found it better)
    colour: HsvRange = field(default_factory=HsvRange)  # colour range of the `color` segmenter


@dataclass
class CountConfig:
    """The cascade: outliers -> DBSCAN -> merge fragments -> volume test -> split multi-fruit -> prune.
    Evidence for the defaults: experiments/results/recall.md and photos_sfm.md."""

    # 1. radius outlier removal
    outlier_radius_voxels: float = knob(2.0, positive)  # neighbourhood radius, in voxels
    # keep points with at least this share of the neighbours a surface (or solid) has
    outlier_fill: float = knob(0.25, fraction)
    # 2. DBSCAN
    dbscan_eps_voxels: float = knob(1.8, positive)  # joins face and edge neighbours of the export grid
    dbscan_min_samples: int = knob(4, at_least(1))
    # 3. merge fragments (one fruit cut by a leaf)
    merge_radii: float = knob(1.0, non_negative)  # centres closer than this many radii may be one fruit ...
    merge_max_extent_radii: float = knob(2.6, positive)  # ... if the union still fits in one fruit's extent
    # 4. volume and extent test
    volume: VolumeMeasure = VolumeMeasure.voxels
    multi_volume_ratio: float = knob(1.11, positive)  # volume above 1/0.9 of the template's: may be several (paper)
    multi_extent_radii: float = knob(2.7, positive)  # principal extent above this: may be several fruit
    prune_volume_ratio: float = knob(0.3, non_negative)  # below this share of the template's volume: noise (paper)
    min_points: int = knob(8, at_least(1))  # clusters with fewer points are pruned
    # a pruned cluster of at least this share of the template's volume is one fruit where its views see fruit ...
    keep_seen_volume_ratio: float = knob(0.1, non_negative("a share of the template's volume >= 0"))
    # ... this many times as often as at the cloud's single fruit (0: off; off for shells)
    keep_seen_share_solid: float = knob(0.75, non_negative("a multiple of the single fruit's view share >= 0 (0: off)"))
    keep_seen_share_surface: float = knob(0.0, non_negative("a multiple of the single fruit's view share >= 0 (0: off)"))
    # 5. split by agglomerative clustering, k chosen by symmetric Hausdorff to k templates
    max_k: int = knob(6, at_least(1))
    min_separation_radii: float = knob(1.5, non_negative)  # two fruit centres are at least this far apart, in r_lo
    min_separation_radii_solid: float = knob(1.7, non_negative)  # for solids: a blurred fruit's halves lie 0.7-1.35 r apart
    tie_voxels: float = knob(0.5, non_negative)  # a larger k must beat a smaller one by this many voxels ...
    # ... and by this share of one fruit's own score (a solid's blurred edge, which more templates always shave)
    split_gain_solid: float = knob(0.5, non_negative("a number >= 0 (0: the tie margin only)"))
    split_gain_surface: float = knob(0.0, non_negative("a number >= 0 (0: the tie margin only)"))
    instances: InstanceSource = InstanceSource.auto  # where the views' fruit instances come from
    # point pairs one fruit in some view must show before the views choose k
    instance_min_pairs: int = knob(200, at_least(1)("an integer >= 1 (pairs showing one fruit)"))
    # views' worth of the position prior in the views' partition tree
    instance_prior_views: float = knob(2.0, positive("a number of views > 0"))
    # ids cut from masks: silhouettes whose centres lie over 2 r sqrt(1 - c²) apart are two fruit
    instance_core: float = knob(0.85, fraction)
    # an id over more than this many fruit silhouettes is no evidence
    instance_max_id_area: float = knob(1.0, positive("a share of the fruit's area > 0"))
    # cut ids lean to fewer fruit: a tie with the shape's larger k goes to the shape, for round fruit
    instance_mask_ties_to_shape: bool = True
    workers: int = knob(0, at_least(0)("an integer >= 0 (0: one per CPU)"))  # processes that split clusters (1: none)
