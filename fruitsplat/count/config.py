"""Typed configs of the counter (conf/count/*.yaml) and of the fruit's size and template (conf/fruit/*.yaml).

Every length of the cascade is a multiple of the fruit radius r or of the export voxel size v, so one
physical number sets them all; each can be pinned to an absolute value (world units) instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import List, Optional

from fruitsplat.cloud import Fill
from fruitsplat.segment.config import HsvRange
from fruitsplat.size import SizeOptions


class InstanceSource(str, Enum):
    """Where the count reads which fruit each view shows, to decide how many fruit a cluster holds."""

    auto = "auto"  # the dataset's per-view instance maps where it has them (fruitsplat-synth writes them), else masks
    files = "files"  # the dataset's instance maps, an error where a view has none
    masks = "masks"  # ids cut from the views' fruit masks (segment.instances), an error where the capture has none
    none = "none"  # the shape alone


class VolumeMeasure(str, Enum):
    voxels = "voxels"  # occupied voxels of edge volume_voxel_radii * r
    hull = "hull"  # convex hull volume


@dataclass
class FruitConfig:
    """The fruit being counted. radius null: taken from the dataset (synthetic scenes) or estimated from the cloud."""

    name: str = "apple"
    shape: str = "sphere"  # sphere | ellipsoid | pear
    radius: Optional[float] = None  # long semi-axis, input-frame units; null: the dataset's, else measured
    size_m: Optional[float] = None  # long diameter in metres, a hint that makes outputs metric (input frame in metres)
    estimate: SizeOptions = field(default_factory=SizeOptions)  # measuring the radius from masks and depths
    axes: List[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # semi-axes relative to radius
    size_spread: float = 0.2  # expected relative size variation between fruit
    template_ply: Optional[str] = None  # a fruit scan (PLY, any scale: normalised to `radius`) instead of `shape`
    fill: Fill = Fill.auto  # shells or solids in the exported cloud (auto: what the field makes); templates match
    prompt: str = "apple"  # text prompt of open-vocabulary segmenters: a singular noun (the paper found it better)
    colour: HsvRange = field(default_factory=HsvRange)  # colour range of the `color` segmenter


@dataclass
class CountConfig:
    """The cascade: outliers -> DBSCAN -> merge fragments -> volume test -> split multi-fruit -> prune."""

    max_voxels_per_radius: float = 8.0  # finer clouds are voxel-downsampled to radius / this first
    # 1. radius outlier removal
    outlier_radius_voxels: float = 2.0  # neighbourhood radius, in voxels
    outlier_radius: float = 0.0  # absolute override (0: derived)
    outlier_fill: float = 0.25  # keep points with at least this share of the neighbours a surface has
    outlier_min_neighbours: int = 0  # absolute override (0: derived)
    # 2. DBSCAN
    dbscan_eps_voxels: float = 1.8  # joins face and edge neighbours of the export grid
    dbscan_eps: float = 0.0
    dbscan_min_samples: int = 4
    # 3. merge fragments (one fruit cut by a leaf)
    merge_radii: float = 1.0  # centres closer than this many radii may be one fruit
    merge_distance: float = 0.0
    merge_max_extent_radii: float = 2.6  # ... if the union still fits in one fruit's extent
    # 4. volume and extent test
    volume: VolumeMeasure = VolumeMeasure.voxels
    volume_voxel_radii: float = 0.34  # edge of the volume voxels, in radii
    multi_volume_ratio: float = 1.11  # volume above 1/0.9 of the template's: may be several fruit (paper)
    multi_extent_radii: float = 2.7  # principal extent above this: may be several fruit
    prune_volume_ratio: float = 0.3  # below this share of the template's volume: noise, pruned (paper ~0.3; recall.md)
    min_points: int = 8  # clusters with fewer points are pruned
    # a pruned cluster of at least this share of the template's volume is one fruit where its views see fruit...
    keep_seen_volume_ratio: float = 0.1
    # ... this many times as often as at the cloud's single fruit (0: off; off for shells, recall.md "keep seen")
    keep_seen_share_solid: float = 0.75
    keep_seen_share_surface: float = 0.0
    # 5. split by agglomerative clustering, k chosen by symmetric Hausdorff to k templates
    max_k: int = 6
    min_separation_radii: float = 1.5  # two fruit centres are at least this far apart (non-overlap), in r_lo
    min_separation_radii_solid: float = 1.7  # for solids: a blurred fruit's halves lie 0.7-1.35 r apart (recall.md)
    hausdorff_percentile: float = 95.0  # robust Hausdorff: this percentile of the distances, not the max
    tie_voxels: float = 0.5  # a larger k must beat a smaller one by this many voxels
    # ... and by this share of one fruit's own score (a solid's blurred edge, which more templates always shave;
    # none for shells, whose residual no template explains: recall.md)
    split_gain_solid: float = 0.5
    split_gain_surface: float = 0.0
    instances: InstanceSource = InstanceSource.auto  # where the views' fruit instances come from
    instance_min_pairs: int = 200  # point pairs one fruit in some view must show before the views choose k
    instance_prior_views: float = 2.0  # views' worth of the position prior in the views' partition tree
    # ids cut from masks: silhouettes whose centres lie over 2 r sqrt(1 - c²) apart are two fruit (photos_sfm.md)
    instance_core: float = 0.85
    instance_max_id_area: float = 1.0  # an id over more than this many fruit silhouettes is no evidence
    # cut ids lean to fewer fruit: a tie with the shape's larger k goes to the shape, for round fruit (photos_sfm.md)
    instance_mask_ties_to_shape: bool = True
    workers: int = 0  # processes that split clusters (0: one per CPU where the work pays for them; 1: none)
    # size estimation when the fruit radius is unknown
    estimate_min_points: int = 30  # clusters used for the estimate need this many points
