"""FruitCloud + fruit size -> CountResult: the cascaded counter (paper §III-E) with every length derived from r and v.

1. radius outlier removal; 2. DBSCAN; 3. merge fragments of one fruit; 4. volume and extent test
against the template; 5. split multi-fruit clusters by agglomerative (ward) clustering for k = 1..N,
k chosen by the smallest robust symmetric Hausdorff distance between the cluster and k templates, where
each extra fruit must lower it by a margin: half a voxel, and for solids half of one fruit's own score; or,
where the count is given the views' fruit instances and they show enough of the cluster, k whose groups
agree best with the fruit the views show (count/instances.py); 6. prune tiny clusters, but keep a solid's where
the views' fruit instances show fruit at its points nearly as often as at the cloud's single fruit (what a few
views saw of a fruit hidden in the rest).

Real exports are partial fruit (one side, cut by leaves), as shells or as solids (the cloud's `fill`:
a NeRF's density stays high inside fruit, Gaussians sit on the surface). So the split compares like
with like: each sub-fruit's template is the cap of the shell or solid template that faces the same way
as the points it explains, centred where a sphere fit (shells) or the centroid (solids) of those points
puts the fruit's centre; and k is only allowed where the sub-fruit centres are as far apart as
non-overlapping fruit must be.

The parts: count/geometry.py measures point groups (volume, extent, centre, Hausdorff score), count/split.py
chooses a multi-fruit cluster's k, and this module chains the steps over `Group`s of the cloud.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from fruitsplat.cloud import Fill, FruitCloud
from fruitsplat.count.config import CountConfig, FruitConfig
from fruitsplat.count.geometry import (dbscan, fit_sphere_centre, fruit_centre, principal_extent, radius_bounds,
                                       single_score, volume_of, voxel_downsample)
from fruitsplat.count.instances import InstanceViews, fruit_shares, point_labels
from fruitsplat.count.split import SplitResult, count_workers, split_clusters
from fruitsplat.count.templates import Template, make_template

SINGLE, MULTI, MERGED, PRUNED = "single", "multi", "merged", "pruned"
# finer clouds are voxel-downsampled to radius / this first: eight voxels per radius keep a fruit's shape, and the
# cascade's cost then does not grow with the export resolution
MAX_VOXELS_PER_RADIUS = 8.0
VOLUME_VOXEL_RADII = 0.34  # edge of the voxels a cluster's volume is counted in, in fruit radii (about 100 to a sphere)
ESTIMATE_MIN_POINTS = 30  # clusters that measure the fruit size need this many points for a stable sphere fit
SPHERE_FIT_MAX_EXTENTS = 2.0  # a fitted radius beyond twice the cluster's half-extent is a fragment's blow-up
K_CAP_MARGIN = 1.5  # fruit counts tried in a split: up to 1.5x what volume and extent suggest, plus one
SINGLE_SCORE_SAMPLE = 64  # one-fruit clusters scored for the residual a split must beat; their median is stable
SINGLE_SCORE_MIN = 5  # with fewer one-fruit clusters the residual is unknown and only the tie margin applies
# points of a cluster whose instance ids are read in every view: pair counts of a few hundred points already
# separate one fruit from two, and reading them costs a projection per view
INSTANCE_SAMPLE = 300
DEPTH_TOLERANCE_VOXELS = 2.0  # the front layer: a surface sampled on the grid is about two voxels thick
KEEP_SEEN_SINGLES = 200  # single fruit whose view share sets the bar a small cluster must reach


@dataclass
class Cluster:
    kind: str  # single | multi | merged | pruned
    k: int  # fruit counted in this cluster
    n_points: int
    volume: float  # world units³, measured like the template's
    extent: float  # principal extent (robust), world units
    score: float  # Hausdorff score of the chosen k (nan where no split was tried)
    centres: np.ndarray  # (k, 3)


@dataclass
class Group:
    """One DBSCAN cluster (fragments merged) and what the volume and extent test says of it."""

    label: int
    idx: np.ndarray  # (M,) its points, as indices into the outlier-free cloud
    volume: float  # world units³, measured like the template's
    extent: float  # principal extent, world units
    test: str  # pruned | single | multi


@dataclass
class CountParams:
    """Every parameter the cascade actually used, in world units."""

    radius: float
    radius_estimated: bool
    voxel: float
    outlier_radius: float
    outlier_min_neighbours: int
    dbscan_eps: float
    dbscan_min_samples: int
    merge_distance: float
    template_volume: float
    volume_voxel: float
    fill: str = Fill.surface.value  # shells or solids, as the cascade read the cloud
    single_score: float = 0.0  # median Hausdorff score of one-fruit clusters (world units; 0: too few to tell)
    instance_views: int = 0  # views whose fruit instances the split read (0: the shape alone)
    instance_source: str = ""  # where those instances came from (count.instances: files or masks)
    split_by_views: int = 0  # clusters whose fruit count the views chose
    kept_by_views: int = 0  # clusters under the prune volume counted as one fruit because their views see fruit


@dataclass
class CountResult:
    count: int
    centres: np.ndarray  # (count, 3) world units
    clusters: list[Cluster] = field(default_factory=list)
    params: CountParams | None = None
    n_input: int = 0
    n_after_outliers: int = 0
    labels: np.ndarray | None = None  # (M,) index into `clusters` per input point, -1 for outliers and noise

    def kinds(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.clusters:
            out[c.kind] = out.get(c.kind, 0) + 1
        return out

    def splits_tried(self) -> int:
        """Clusters the split searched for their fruit count: only those have a score."""
        return sum(not math.isnan(c.score) for c in self.clusters)


def members_of(labels: np.ndarray) -> dict[int, np.ndarray]:
    """label -> the indices (ascending) of its points, for every label >= 0: one sort instead of a pass over
    all points per cluster."""
    order = np.argsort(labels, kind="stable")
    sorted_labels = labels[order]
    values, starts = np.unique(sorted_labels, return_index=True)
    groups = np.split(order, starts[1:])
    return {int(v): g for v, g in zip(values, groups) if v >= 0}


def _merge_fragments(points: np.ndarray, labels: np.ndarray, n: int, merge_distance: float,
                     max_extent: float, single_extent: float, r_lo: float, r_hi: float,
                     fill: Fill) -> tuple[np.ndarray, set]:
    """Union clusters whose centres are within merge_distance when each is smaller than one fruit
    and the union still fits in `max_extent`. Returns new labels and the ids that absorbed others.

    A cluster's centre is fruit_centre's: for shells a sphere fit, not the centroid, since fragments of one
    fruit share that centre wherever the leaf cut them, while the centroids of two caps can be a radius apart."""
    if n < 2:
        return labels, set()
    of = members_of(labels)
    centres = np.stack([fruit_centre(points[of[j]], fill, r_lo, r_hi) for j in range(n)])
    extents = np.array([principal_extent(points[of[j]]) for j in range(n)])
    owner = np.arange(n)  # cluster id -> the id it was merged into
    members = {j: [j] for j in range(n)}
    pairs = cKDTree(centres).query_pairs(merge_distance, output_type="ndarray")
    order = np.argsort(np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1))
    merged = set()
    for a, b in pairs[order]:
        ra, rb = owner[a], owner[b]
        if ra == rb or extents[ra] > single_extent or extents[rb] > single_extent:
            continue
        ext = principal_extent(points[np.concatenate([of[j] for j in members[ra] + members[rb]])])
        if ext <= max_extent:
            for j in members[rb]:
                owner[j] = ra
            members[ra] += members.pop(rb)
            extents[ra] = ext
            merged.add(ra)
            merged.discard(rb)
    return np.where(labels >= 0, owner[np.maximum(labels, 0)], -1), merged


def instance_evidence(clusters: list[np.ndarray], cloud: np.ndarray, views: InstanceViews, voxel: float,
                      template: Template) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per cluster (M_i, 3): (indices (S_i,) of a fixed random sample of its points, their instance ids (S_i, N) in
    the views), read in one pass over the views with the whole cloud (P, 3), of grid spacing `voxel`, as occluder.
    Only the cloud's front layer at a pixel shows the fruit seen there (a touching fruit behind it starts within
    a radius), and only views where the template's smallest semi-axis spans a few pixels."""
    rng = np.random.default_rng(0)
    picks = [np.sort(rng.choice(len(c), min(len(c), INSTANCE_SAMPLE), replace=False)) for c in clusters]
    if not picks:
        return []
    labels = point_labels(views, cloud, np.concatenate([c[i] for c, i in zip(clusters, picks)]),
                          DEPTH_TOLERANCE_VOXELS * voxel, float(template.semi_axes.min()), template.silhouette_area)
    bounds = np.cumsum([0] + [len(i) for i in picks])
    return [(i, labels[a:b]) for i, a, b in zip(picks, bounds[:-1], bounds[1:])]


def evenly_spaced(n: int, most: int) -> np.ndarray:
    """Indices (≤ most,) int of up to `most` of n items in order, spread evenly over them (all when n ≤ most)."""
    return np.linspace(0, n - 1, min(n, most)).round().astype(int)


def keep_seen_small(groups: list[Group], kept: np.ndarray, views: InstanceViews, voxel: float,
                    template_volume: float, volume_ratio: float, share: float, min_points: int) -> int:
    """Turn the pruned groups of at least `min_points` points and `volume_ratio` of the template's volume whose
    points the views show as fruit at least `share` times as often as the cloud's single fruit (the median
    `fruit_shares` of up to KEEP_SEEN_SINGLES of them) into single fruit, in place; how many it turned."""
    small = [g for g in groups
             if g.test == PRUNED and len(g.idx) >= min_points and g.volume >= volume_ratio * template_volume]
    singles = [g for g in groups if g.test == SINGLE]
    if not small or len(singles) < SINGLE_SCORE_MIN:
        return 0
    singles = [singles[i] for i in evenly_spaced(len(singles), KEEP_SEEN_SINGLES)]
    shares = fruit_shares(views, kept, [kept[g.idx] for g in small + singles], DEPTH_TOLERANCE_VOXELS * voxel,
                          INSTANCE_SAMPLE)
    bar = share * float(np.median(shares[len(small):]))
    turned = [g for g, s in zip(small, shares) if s >= bar]
    for g in turned:
        g.test = SINGLE
    return len(turned)


def cloud_fill(cloud: FruitCloud, fruit: FruitConfig) -> Fill:
    """Shells or solids: fruit.fill, or where that is auto the cloud's own (what its field makes)."""
    return Fill(cloud.fill if fruit.fill == Fill.auto else fruit.fill)


def estimate_radius(cloud: FruitCloud, cfg: CountConfig) -> float:
    """Fruit radius from the cloud itself: the median sphere-fit radius of the clusters that look like one fruit.

    A first pass clusters with lengths derived from the voxel size only; clusters are mostly single
    fruit, so the median of their fitted radii is robust to the pairs and fragments among them.
    """
    v = cloud.voxel_size
    pts = cloud.points
    if len(pts) < ESTIMATE_MIN_POINTS:
        raise ValueError(f"count: {len(pts)} points are too few to estimate the fruit size; set fruit.radius")
    labels = dbscan(pts, cfg.dbscan_eps_voxels * v, cfg.dbscan_min_samples)
    radii, extents = [], []
    for idx in members_of(labels).values():
        p = pts[idx]
        if len(p) < ESTIMATE_MIN_POINTS:
            continue
        c = fit_sphere_centre(p, 0.0, np.inf)
        radii.append(np.median(np.linalg.norm(p - c, axis=1)))
        extents.append(principal_extent(p) / 2)
    if not radii:
        raise ValueError("count: no cluster is large enough to estimate the fruit size; set fruit.radius")
    radii, extents = np.asarray(radii), np.asarray(extents)
    # a sphere fit to a flat fragment can blow up: trust fits that agree with the cluster's own extent
    ok = radii <= SPHERE_FIT_MAX_EXTENTS * extents
    return float(np.median(radii[ok] if ok.any() else extents))


def sphere_fit_radius_ratio(fruit: FruitConfig, fill: Fill) -> float:
    """What `estimate_radius` reads on one whole fruit of radius 1 of this shape and fill: the sphere fit of
    an elongated fruit sees its mean radius, not its long semi-axis, and the points of a solid lie inside
    it, so the estimate is divided by this."""
    unit = make_template(fruit, 1.0, 1.0 / 8, fill)
    c = fit_sphere_centre(unit.points, 0.0, np.inf)
    return float(np.median(np.linalg.norm(unit.points - c, axis=1)))


def template_is_round(template: Template, fruit: FruitConfig) -> bool:
    """Whether the template's short semi-axis is within the fruit's size spread of its long one: an upright
    template then fits a fruit hanging at any slant about as well as it fits fruit of another size. A longer one
    splits a slanted fruit in two (lemons, pears, mangos)."""
    return bool(template.semi_axes.min() >= (1 - fruit.size_spread) * template.semi_axes.max())


@dataclass
class Lengths:
    """The cascade's lengths (world units), each derived from the fruit radius r and the voxel v."""

    outlier_radius: float
    outlier_min_neighbours: int
    dbscan_eps: float
    merge_distance: float
    volume_voxel: float

    @classmethod
    def of(cls, cfg: CountConfig, r: float, v: float, fill: Fill) -> "Lengths":
        outlier_radius = cfg.outlier_radius_voxels * v
        per_neighbourhood = (math.pi * (outlier_radius / v) ** 2 if fill == Fill.surface
                             else 4 / 3 * math.pi * (outlier_radius / v) ** 3)
        min_nb = max(1, int(round(cfg.outlier_fill * per_neighbourhood)))
        return cls(outlier_radius, min_nb, cfg.dbscan_eps_voxels * v, cfg.merge_radii * r, VOLUME_VOXEL_RADII * r)


def counting_radius(cloud: FruitCloud, fruit: FruitConfig, cfg: CountConfig, radius: float | None,
                    fill: Fill) -> tuple[float, bool]:
    """(the fruit radius the cascade counts with, whether it was estimated from the cloud)."""
    r = radius if radius else fruit.radius
    if r:
        return r, False
    return estimate_radius(cloud, cfg) / sphere_fit_radius_ratio(fruit, fill), True


def classify_groups(kept: np.ndarray, labels: np.ndarray, cfg: CountConfig, template: Template, template_volume: float,
                volume_voxel: float) -> list[Group]:
    """Step 4, in ascending label order: a group too small or of too little volume is pruned; one of more volume
    or extent than one fruit may have holds several; the rest are single fruit."""
    groups = []
    for j, idx in members_of(labels).items():
        p = kept[idx]
        vol = volume_of(p, cfg.volume, volume_voxel)
        ext = principal_extent(p)
        ratio = vol / template_volume if template_volume > 0 else 0.0
        if len(p) < cfg.min_points or ratio < cfg.prune_volume_ratio:
            test = PRUNED
        elif ratio > cfg.multi_volume_ratio or ext > cfg.multi_extent_radii * template.semi_axes.max():
            test = MULTI
        else:
            test = SINGLE
        groups.append(Group(j, idx, vol, ext, test))
    return groups


def split_margin(groups: list[Group], kept: np.ndarray, template: Template, cfg: CountConfig, fruit: FruitConfig,
                 v: float) -> tuple[float, float]:
    """(how much a larger k must lower a split's score, world units; what one fruit's points score against their
    template in this cloud, the residual a split must beat, 0 where too few single fruit tell it)."""
    gain = cfg.split_gain_solid if template.fill == Fill.solid else cfg.split_gain_surface
    singles = [g.idx for g in groups if g.test == SINGLE]
    picked = evenly_spaced(len(singles), SINGLE_SCORE_SAMPLE)
    one_fruit = (float(np.median([single_score(kept[singles[i]], template, fruit) for i in picked]))
                 if gain > 0 and len(singles) >= SINGLE_SCORE_MIN else 0.0)
    return max(cfg.tie_voxels * v, gain * one_fruit), one_fruit


def split_jobs(groups: list[Group], kept: np.ndarray, views: InstanceViews | None, v: float, template: Template,
               template_volume: float, single_extent: float, max_k: int) -> list:
    """Step 5's work: per multi-fruit group (points, the largest k worth trying, its views' evidence). The bound on
    k from both measures keeps each search short."""
    multi = [g for g in groups if g.test == MULTI]
    evidence = instance_evidence([kept[g.idx] for g in multi], kept, views, v, template) if views else None
    jobs = []
    for n, g in enumerate(multi):
        suggested = max(g.volume / template_volume if template_volume > 0 else 0.0, g.extent / single_extent)
        k_cap = int(min(max_k, max(2, math.ceil(suggested * K_CAP_MARGIN) + 1)))
        jobs.append((kept[g.idx], k_cap, evidence[n] if evidence else None))
    return jobs


def clusters_of(groups: list[Group], splits: list[SplitResult], kept: np.ndarray, keep: np.ndarray, n_points: int,
                merged: set, centre_of) -> tuple[list[Cluster], np.ndarray]:
    """Step 6: one Cluster per group in label order (a multi group's from its split, in order), and per point
    (n_points,) the index of its cluster (-1: removed as an outlier or noise)."""
    clusters, out_labels = [], np.full(n_points, -1)
    splits = iter(splits)
    for g in groups:
        p = kept[g.idx]
        if g.test == PRUNED:
            clusters.append(Cluster(PRUNED, 0, len(p), g.volume, g.extent, math.nan, np.empty((0, 3))))
        elif g.test == MULTI:
            split = next(splits)
            kind = MULTI if split.k > 1 else (MERGED if g.label in merged else SINGLE)
            clusters.append(Cluster(kind, split.k, len(p), g.volume, g.extent, split.score, split.centres))
        else:
            kind = MERGED if g.label in merged else SINGLE
            clusters.append(Cluster(kind, 1, len(p), g.volume, g.extent, math.nan, centre_of(p)[None]))
        out_labels[keep[g.idx]] = len(clusters) - 1
    return clusters, out_labels


def count_fruit(cloud: FruitCloud, fruit: FruitConfig, cfg: CountConfig, radius: float | None = None,
                views: InstanceViews | None = None) -> CountResult:
    """Run the cascade on a fruit cloud. `radius` (world units) overrides fruit.radius; with neither it is estimated.
    With `views` (in the cloud's frame), a cluster's split follows the fruit instances the views show."""
    v = cloud.voxel_size
    fill = cloud_fill(cloud, fruit)
    r, estimated = counting_radius(cloud, fruit, cfg, radius, fill)
    pts_in = cloud.points
    if r / v > MAX_VOXELS_PER_RADIUS:
        # a finer export than the counter needs: thin it to the coarsest voxel that keeps the shapes,
        # so the cascade's cost does not grow with the export resolution
        v = r / MAX_VOXELS_PER_RADIUS
        pts, to_coarse = voxel_downsample(pts_in, v)
    else:
        pts, to_coarse = pts_in, np.arange(len(pts_in))
    template = make_template(fruit, r, v, fill)
    lengths = Lengths.of(cfg, r, v, fill)
    template_volume = volume_of(template.points, cfg.volume, lengths.volume_voxel)
    params = CountParams(r, estimated, v, lengths.outlier_radius, lengths.outlier_min_neighbours, lengths.dbscan_eps,
                         cfg.dbscan_min_samples, lengths.merge_distance, template_volume, lengths.volume_voxel,
                         fill.value, instance_views=len(views.cameras) if views else 0,
                         instance_source=views.source if views else "")
    result = CountResult(0, np.empty((0, 3)), [], params, len(pts_in), 0, np.full(len(pts_in), -1))
    if len(pts) == 0:
        return result

    # 1. radius outlier removal (count includes the point itself)
    n_nb = (cKDTree(pts).query_ball_point(pts, lengths.outlier_radius, return_length=True,
                                          workers=count_workers(cfg)) - 1)
    keep = np.flatnonzero(n_nb >= lengths.outlier_min_neighbours)
    result.n_after_outliers = len(keep)
    if len(keep) == 0:
        return result
    kept = pts[keep]
    # 2. DBSCAN; 3. merge fragments of one fruit
    labels = dbscan(kept, lengths.dbscan_eps, cfg.dbscan_min_samples)
    single_extent = 2 * template.semi_axes.max() * (1 + fruit.size_spread)
    r_lo, r_hi = radius_bounds(template, fruit)
    labels, merged = _merge_fragments(kept, labels, int(labels.max()) + 1, lengths.merge_distance,
                                      cfg.merge_max_extent_radii * template.semi_axes.max(), single_extent, r_lo, r_hi,
                                      fill)
    # 4. volume and extent test
    groups = classify_groups(kept, labels, cfg, template, template_volume, lengths.volume_voxel)
    margin, params.single_score = split_margin(groups, kept, template, cfg, fruit, v)
    keep_share = cfg.keep_seen_share_solid if fill == Fill.solid else cfg.keep_seen_share_surface
    if views is not None and keep_share > 0:
        params.kept_by_views = keep_seen_small(groups, kept, views, v, template_volume, cfg.keep_seen_volume_ratio,
                                               keep_share, cfg.min_points)
    # 5. split. Ids cut from masks lean to fewer fruit: they join fruit whose silhouettes the cut could not tell
    # apart. The shape breaks their ties only where its upright template fits a fruit in any orientation
    jobs = split_jobs(groups, kept, views, v, template, template_volume, single_extent, cfg.max_k)
    ties_to_shape = (views is not None and views.source == "masks" and cfg.instance_mask_ties_to_shape
                     and template_is_round(template, fruit))
    splits = split_clusters(jobs, template, cfg, fruit, margin, ties_to_shape)
    # 6. prune, and the clusters in label order
    result.clusters, out_labels = clusters_of(groups, splits, kept, keep, len(pts), merged,
                                              lambda p: fruit_centre(p, fill, r_lo, r_hi))
    params.split_by_views = sum(split.by_views for split in splits)
    centres = [c.centres for c in result.clusters if c.kind != PRUNED]
    result.centres = np.concatenate(centres) if centres else np.empty((0, 3))
    result.count = len(result.centres)
    result.labels = out_labels[to_coarse]  # per input point
    return result
