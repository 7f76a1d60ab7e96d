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
"""

from __future__ import annotations

import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from fruitsplat.cloud import Fill, FruitCloud
from fruitsplat.count.config import CountConfig, FruitConfig, VolumeMeasure
from fruitsplat.count.instances import (InstanceViews, agreement, agreement_and_halves, fruit_shares,
                                        halves_agreement, instance_tree, point_labels, views_halves)
from fruitsplat.count.templates import Template, make_template
from fruitsplat.deps import open3d as _open3d

SINGLE, MULTI, MERGED, PRUNED = "single", "multi", "merged", "pruned"
WARD_SAMPLE = 1500  # points of a cluster the ward tree is built on
REFINE_STEPS = 3  # sphere k-means iterations after the ward split
HAUSDORFF_SAMPLE = 4000  # query points per direction of the robust Hausdorff distance
SPHERE_FIT_MAX_EXTENTS = 2.0  # a fitted radius beyond twice the cluster's half-extent is a fragment's blow-up
# the fixed-radius sphere refit (a cap too flat or noisy for the algebraic fit) runs on at most this many of the
# points, since its centre's error from the subsample (~noise / sqrt(2000)) is far below a voxel, and stops once a
# step is below this share of the radius (~1/100 voxel at 8 voxels per radius): on a shallow cap its Gauss-Newton
# converges linearly and used to take all 15 iterations for digits no count can see
SPHERE_REFIT_SAMPLE = 2000
SPHERE_REFIT_TOLERANCE = 1e-3
NORMAL_EQUATIONS_MIN_EIG = 1e-8  # smallest / largest eigenvalue of aᵀa the normal equations are trusted with
K_CAP_MARGIN = 1.5  # fruit counts tried in a split: up to 1.5x what volume and extent suggest, plus one
SINGLE_SCORE_SAMPLE = 64  # one-fruit clusters scored for the residual a split must beat; their median is stable
# with count.workers=0 the splits go to worker processes only past this many (points x fruit counts tried): they
# cost ~4 us each, so less work takes less time than starting the workers (~1 s on 2 cores)
POOL_MIN_WORK = 500_000
SINGLE_SCORE_MIN = 5  # with fewer one-fruit clusters the residual is unknown and only the tie margin applies
# points of a cluster whose instance ids are read in every view: pair counts of a few hundred points already
# separate one fruit from two, and reading them costs a projection per view
INSTANCE_SAMPLE = 300
DEPTH_TOLERANCE_VOXELS = 2.0  # the front layer: a surface sampled on the grid is about two voxels thick
KEEP_SEEN_SINGLES = 200  # single fruit whose view share sets the bar a small cluster must reach
INSTANCE_TIE = 0.02  # an extra fruit must raise the pair agreement by this much: ids at fruit edges are noisy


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


def volume_of(points: np.ndarray, measure: VolumeMeasure, voxel: float) -> float:
    """Volume of a point set: occupied voxels of edge `voxel`, or the convex hull."""
    if len(points) == 0:
        return 0.0
    if measure == VolumeMeasure.hull:
        try:
            return float(ConvexHull(points).volume)
        except (QhullError, ValueError):
            return 0.0
    return float(len(np.unique(np.floor(points / voxel).astype(np.int64), axis=0))) * voxel**3


def principal_extent(points: np.ndarray) -> float:
    """Robust length (2nd to 98th percentile) of the point set along its main axis."""
    if len(points) < 3:
        return 0.0
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt[0]
    lo, hi = np.percentile(along, [2, 98])
    return float(hi - lo)


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (M,) of points (M, 3), -1 for noise; min_samples counts the point itself. open3d's, which
    gives scikit-learn's partition about 4x faster on a million points."""
    o3d = _open3d()

    if len(points) == 0:
        return np.zeros(0, int)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    return np.asarray(cloud.cluster_dbscan(eps, min_samples, print_progress=False), dtype=int)


def _least_squares(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin |a x - b| for a tall a (n, k) of small k: the normal equations, far cheaper than an SVD of a. They
    square a's condition number, so a nearly degenerate a (points on a line or a tiny cap) goes to lstsq."""
    ata = a.T @ a
    eig = np.linalg.eigvalsh(ata)
    if eig[0] > NORMAL_EQUATIONS_MIN_EIG * eig[-1]:
        return np.linalg.solve(ata, a.T @ b)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def fit_sphere_centre(points: np.ndarray, r_lo: float, r_hi: float) -> np.ndarray:
    """Centre of the sphere that best fits the points, with its radius kept in [r_lo, r_hi].

    An algebraic fit gives the centre of curvature even for a cap; where its radius leaves the
    allowed range (a flat or noisy cap), the centre is refitted with the radius clamped.
    """
    centroid = points.mean(0)
    if len(points) < 4:
        return centroid
    local = points - centroid  # centred coordinates keep the linear system well conditioned at any scale
    a = np.column_stack([2 * local, np.ones(len(points))])
    b = (local**2).sum(1)
    sol = _least_squares(a, b)
    r2 = sol[3] + sol[:3] @ sol[:3]
    centre = sol[:3] + centroid
    r = math.sqrt(r2) if r2 > 0 else 0.0
    if r_lo <= r <= r_hi and np.linalg.norm(centre - centroid) <= r_hi:
        return centre
    r_fix = float(np.clip(r, r_lo, r_hi))
    if len(points) > SPHERE_REFIT_SAMPLE:
        points = points[np.random.default_rng(0).choice(len(points), SPHERE_REFIT_SAMPLE, replace=False)]
    # start inside the fruit: from the centroid, away from the points' best plane, toward the algebraic centre
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2]
    if np.dot(centre - centroid, normal) < 0:
        normal = -normal
    c = centroid + normal * 0.5 * r_fix
    for _ in range(15):  # Gauss-Newton on sum (|p - c| - r)^2
        d = points - c
        dist = np.linalg.norm(d, axis=1) + 1e-12
        jac = -d / dist[:, None]
        res = dist - r_fix
        step = _least_squares(jac, -res)
        c = c + step
        if np.linalg.norm(step) < SPHERE_REFIT_TOLERANCE * r_fix:
            break
    return c


def fruit_centre(points: np.ndarray, fill: Fill, r_lo: float, r_hi: float) -> np.ndarray:
    """Where a group of points puts its fruit's centre: a sphere fit for a shell (a cap's centroid lies near the
    surface), the centroid for a solid (a sphere fit to a filled, fuzzy group wanders, and pulls the centres of
    touching fruit together)."""
    return fit_sphere_centre(points, r_lo, r_hi) if fill == Fill.surface else points.mean(0)


def _cap_template(template_pts: np.ndarray, centre: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The part of the template (moved to `centre`) that faces the way `group`'s points face from there."""
    rel = group - centre
    dirs = rel / (np.linalg.norm(rel, axis=1, keepdims=True) + 1e-12)
    mean_dir = dirs.mean(0)
    if np.linalg.norm(mean_dir) < 1e-6:
        return template_pts + centre
    mean_dir /= np.linalg.norm(mean_dir)
    cos_cap = np.percentile(dirs @ mean_dir, 2)  # the cap covers 98% of the points' directions
    t_dirs = template_pts / (np.linalg.norm(template_pts, axis=1, keepdims=True) + 1e-12)
    keep = t_dirs @ mean_dir >= cos_cap
    return template_pts[keep] + centre if keep.any() else template_pts + centre


def _hausdorff(a: np.ndarray, b: np.ndarray, percentile: float) -> float:
    """Robust symmetric Hausdorff: the larger of the two directed distances' percentiles.

    Percentiles of a random subsample of the query side are as good as of all points, and cheaper."""
    rng = np.random.default_rng(0)
    a_q = a if len(a) <= HAUSDORFF_SAMPLE else a[rng.choice(len(a), HAUSDORFF_SAMPLE, replace=False)]
    b_q = b if len(b) <= HAUSDORFF_SAMPLE else b[rng.choice(len(b), HAUSDORFF_SAMPLE, replace=False)]
    d_ab = cKDTree(b).query(a_q)[0]
    d_ba = cKDTree(a).query(b_q)[0]
    return float(max(np.percentile(d_ab, percentile), np.percentile(d_ba, percentile)))


def radius_bounds(template: Template, fruit: FruitConfig) -> tuple[float, float]:
    """Range of radii a sphere fit to one fruit of this template may take, given the size spread."""
    return template.semi_axes.min() * (1 - fruit.size_spread), template.semi_axes.max() * (1 + fruit.size_spread)


def single_score(points: np.ndarray, template: Template, cfg: CountConfig, fruit: FruitConfig) -> float:
    """Robust Hausdorff distance (world units) between one fruit's points (M, 3) and its template's cap."""
    r_lo, r_hi = radius_bounds(template, fruit)
    centre = fruit_centre(points, template.fill, r_lo, r_hi)
    return _hausdorff(points, _cap_template(template.points, centre, points), cfg.hausdorff_percentile)


def split_cluster(points: np.ndarray, template: Template, cfg: CountConfig, fruit: FruitConfig, margin: float,
                  max_k: int, evidence: tuple[np.ndarray, np.ndarray] | None = None, ties_to_shape: bool = False
                  ) -> tuple[int, np.ndarray, float, list[float], bool]:
    """Best k in 1..max_k: (k, centres (k, 3), score, scores per k with nan for invalid k, whether the views
    chose k). A larger k must lower the score by `margin` (world units). The template's fill says whether the
    points are shells or solids.

    With `evidence` (indices (S,) into points, their instance ids (S, N) from count.instances.point_labels) that
    holds at least cfg.instance_min_pairs pairs showing one fruit, the views choose instead: the valid k whose
    groups agree best with the instances, where a larger k must raise that agreement by INSTANCE_TIE and its
    agreement with each half of the views (`halves_agreement`). Each k then has two candidate partitions, the ward
    tree's and the views' own (`instance_tree`, scored on views it was not built from), and the one that agrees
    better stands for it. With `ties_to_shape`, a larger k that the shape chooses stands where its agreement is
    within INSTANCE_TIE of the views' choice: ids that lean to joining fruit cannot break that tie."""
    from scipy.cluster.hierarchy import fcluster, ward

    r_lo, r_hi = radius_bounds(template, fruit)
    min_sep = (cfg.min_separation_radii_solid if template.fill == Fill.solid else cfg.min_separation_radii) * r_lo
    min_group = max(cfg.min_points, 3)
    # one ward tree on a subsample serves every k (cut at k clusters); the O(n^2) linkage stays cheap
    # and the other points join their nearest sub-cluster centroid
    rng = np.random.default_rng(0)
    sample = points if len(points) <= WARD_SAMPLE else points[rng.choice(len(points), WARD_SAMPLE, replace=False)]
    tree = ward(sample) if max_k > 1 and len(sample) >= 2 else None
    use_views = (evidence is not None
                 and agreement(np.zeros(len(evidence[0]), int), evidence[1])[1] >= cfg.instance_min_pairs)

    def centre_of(group):
        return fruit_centre(group, template.fill, r_lo, r_hi)

    def settle(labels: np.ndarray, k: int, refine: bool = True) -> tuple[np.ndarray, np.ndarray, list] | None:
        """(labels, centres, groups) of a k-partition of the points, after k-means for spheres where `refine`, or
        None where a group is too small or two centres are closer than fruit can be."""
        groups = [points[labels == j] for j in range(k)]
        if any(len(g) < min_group for g in groups):
            return None
        centres = np.stack([centre_of(g) for g in groups])
        for _ in range(REFINE_STEPS if k > 1 and refine else 0):
            # each point goes to the surface (shells) or centre (solids) nearest to it
            dist = np.linalg.norm(points[:, None] - centres[None], axis=-1)
            near = (np.abs(dist - template.mean_radius) if template.fill == Fill.surface else dist).argmin(1)
            if np.array_equal(near, labels):
                break  # converged: the same groups would give the same centres
            groups = [points[near == j] for j in range(k)]
            if any(len(g) < min_group for g in groups):
                return None
            labels = near
            centres = np.stack([centre_of(g) for g in groups])
        if k > 1:
            sep = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
            np.fill_diagonal(sep, np.inf)
            if sep.min() < min_sep:
                return None
        return labels, centres, groups

    trees = []  # the views' own partition trees (instance_tree): of all views, of the even ones, of the odd ones
    if use_views and max_k > 1:
        shown = points[evidence[0]]
        trees = [instance_tree(shown, ids, 2 * r_hi, cfg.instance_prior_views)
                 for ids in (evidence[1], *views_halves(evidence[1]))]
        nearest = cKDTree(shown).query(points)[1]  # every point joins its nearest evidence point's group

    def views_cut(tree: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, list] | None:
        """A views' tree cut at k groups, settled without k-means: that would pull the boundary between a large and
        a small fruit back to where position alone puts it."""
        sub = fcluster(tree, k, criterion="maxclust") - 1
        return settle(sub[nearest], k, refine=False) if sub.max() + 1 == k else None

    def views_candidate(k: int) -> tuple[tuple[np.ndarray, np.ndarray, list], float, tuple[float, float]] | None:
        """The all-views tree's k groups, and the agreement of the halves' trees with the views they were not built
        from (`halves_agreement`): their mean and each; None where a tree has no valid k groups."""
        cuts = [views_cut(tree, k) for tree in trees]
        if any(c is None for c in cuts):
            return None
        halves = halves_agreement(cuts[2][0][evidence[0]], cuts[1][0][evidence[0]], evidence[1])
        return cuts[0], sum(halves) / 2, halves

    scores, best = [], (1, centre_of(points)[None], math.inf)
    best_agreement, best_halves = -math.inf, (-math.inf, -math.inf)
    by_shape, shape_agreement = best, -math.inf  # the shape's own choice and the views' agreement with it
    for k in range(1, max_k + 1):
        labels = np.zeros(len(points), int) if k == 1 else None
        if k > 1 and len(sample) >= k * min_group:
            sub = fcluster(tree, k, criterion="maxclust") - 1
            if sub.max() + 1 == k:  # else ties in the tree: fewer than k clusters exist
                means = np.stack([sample[sub == j].mean(0) for j in range(k)])
                labels = cKDTree(means).query(points)[1]
        settled = None if labels is None else settle(labels, k)
        agree, halves = -math.inf, (-math.inf, -math.inf)
        if use_views and settled is not None:
            agree, halves = agreement_and_halves(settled[0][evidence[0]], evidence[1])
        by_views = views_candidate(k) if trees and k > 1 else None
        if by_views is not None and by_views[1] > agree:
            settled, agree, halves = by_views
        if settled is None:
            scores.append(math.nan)
            continue
        labels, centres, groups = settled
        union = np.concatenate([_cap_template(template.points, c, g) for c, g in zip(centres, groups)])
        score = _hausdorff(points, union, cfg.hausdorff_percentile)
        scores.append(score)
        if score < by_shape[2] - margin:
            by_shape, shape_agreement = (k, centres, score), agree
        if use_views:
            # an extra fruit must raise the agreement, and with each half of the views: a split that one half
            # alone supports follows that half's ids at the fruit's edges
            if (agree > best_agreement + (INSTANCE_TIE if k > 1 else 0.0)
                    and all(h > b for h, b in zip(halves, best_halves))):
                best, best_agreement, best_halves = (k, centres, score), agree, halves
    if not use_views:
        best = by_shape
    elif ties_to_shape and by_shape[0] > best[0] and shape_agreement >= best_agreement - INSTANCE_TIE:
        best = by_shape
    return best[0], best[1], best[2], scores, use_views


SplitJob = tuple[np.ndarray, int, "tuple[np.ndarray, np.ndarray] | None"]  # points (M, 3), max_k, evidence


def _split_job(job: SplitJob, template: Template, cfg: CountConfig, fruit: FruitConfig,
               margin: float, ties_to_shape: bool) -> tuple[int, np.ndarray, float, list[float], bool]:
    points, max_k, evidence = job
    return split_cluster(points, template, cfg, fruit, margin, max_k, evidence, ties_to_shape)


def split_clusters(jobs: list[SplitJob], template: Template, cfg: CountConfig, fruit: FruitConfig, margin: float,
                   ties_to_shape: bool) -> list[tuple[int, np.ndarray, float, list[float], bool]]:
    """split_cluster of each (points (M, 3), max_k, evidence), in order. The splits are independent and pure Python and
    numpy, one core each, so they run in `cfg.workers` processes (with 0: one per CPU, where there is enough work
    to pay for starting them); the results are the same."""
    workers = count_workers(cfg)
    work = partial(_split_job, template=template, cfg=cfg, fruit=fruit, margin=margin, ties_to_shape=ties_to_shape)
    small = cfg.workers == 0 and sum(len(points) * max_k for points, max_k, _ in jobs) < POOL_MIN_WORK
    if workers <= 1 or len(jobs) < 2 or small:
        return [work(job) for job in jobs]
    # largest first, so no worker is left with a big cluster while the others idle; results go back in job order
    order = sorted(range(len(jobs)), key=lambda i: -len(jobs[i][0]) * jobs[i][1])
    # spawn, not fork: the parent may hold torch's thread pools, which a forked child can deadlock on
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
        done = dict(zip(order, pool.map(work, [jobs[i] for i in order])))
    return [done[i] for i in range(len(jobs))]


def count_workers(cfg: CountConfig) -> int:
    """The processes (or threads) the counter's parallel parts use: cfg.workers, 0 meaning one per usable CPU."""
    return cfg.workers or len(os.sched_getaffinity(0))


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


def keep_seen_small(groups: list[tuple], kept: np.ndarray, views: InstanceViews, voxel: float,
                    template_volume: float, volume_ratio: float, share: float, min_points: int) -> int:
    """Turn the pruned clusters of at least `min_points` points and `volume_ratio` of the template's volume whose
    points the views show as fruit at least `share` times as often as the cloud's single fruit (the median
    `fruit_shares` of up to KEEP_SEEN_SINGLES of them) into single fruit, in place in `groups` (label, indices into
    `kept`, volume, extent, test); how many it turned."""
    small = [n for n, (_, idx, vol, _, test) in enumerate(groups)
             if test == PRUNED and len(idx) >= min_points and vol >= volume_ratio * template_volume]
    singles = [n for n, g in enumerate(groups) if g[4] == SINGLE]
    if not small or len(singles) < SINGLE_SCORE_MIN:
        return 0
    singles = [singles[i] for i in evenly_spaced(len(singles), KEEP_SEEN_SINGLES)]
    shares = fruit_shares(views, kept, [kept[groups[n][1]] for n in small + singles], DEPTH_TOLERANCE_VOXELS * voxel,
                          INSTANCE_SAMPLE)
    bar = share * float(np.median(shares[len(small):]))
    turned = [n for n, s in zip(small, shares) if s >= bar]
    for n in turned:
        groups[n] = (*groups[n][:4], SINGLE)
    return len(turned)


def voxel_downsample(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the mean) per occupied voxel: points (P, 3) and, per input point, its output index (M,)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse = np.unique(flat, return_inverse=True)
    counts = np.bincount(inverse)
    means = np.stack([np.bincount(inverse, weights=points[:, d]) for d in range(3)], 1) / counts[:, None]
    return means, inverse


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
    if len(pts) < cfg.estimate_min_points:
        raise ValueError(f"count: {len(pts)} points are too few to estimate the fruit size; set fruit.radius")
    labels = dbscan(pts, cfg.dbscan_eps_voxels * v, cfg.dbscan_min_samples)
    radii, extents = [], []
    for idx in members_of(labels).values():
        p = pts[idx]
        if len(p) < cfg.estimate_min_points:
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


def count_fruit(cloud: FruitCloud, fruit: FruitConfig, cfg: CountConfig, radius: float | None = None,
                views: InstanceViews | None = None) -> CountResult:
    """Run the cascade on a fruit cloud. `radius` (world units) overrides fruit.radius; with neither it is estimated.
    With `views` (in the cloud's frame), a cluster's split follows the fruit instances the views show."""
    v = cloud.voxel_size
    fill = cloud_fill(cloud, fruit)
    estimated = False
    r = radius if radius else fruit.radius
    if not r:
        r = estimate_radius(cloud, cfg) / sphere_fit_radius_ratio(fruit, fill)
        estimated = True
    pts_in = cloud.points
    if r / v > cfg.max_voxels_per_radius:
        # a finer export than the counter needs: thin it to the coarsest voxel that keeps the shapes,
        # so the cascade's cost does not grow with the export resolution
        v = r / cfg.max_voxels_per_radius
        pts, to_coarse = voxel_downsample(pts_in, v)
    else:
        pts, to_coarse = pts_in, np.arange(len(pts_in))
    template = make_template(fruit, r, v, fill)
    vol_voxel = cfg.volume_voxel_radii * r
    template_volume = volume_of(template.points, cfg.volume, vol_voxel)

    outlier_radius = cfg.outlier_radius or cfg.outlier_radius_voxels * v
    per_neighbourhood = (math.pi * (outlier_radius / v) ** 2 if fill == Fill.surface
                         else 4 / 3 * math.pi * (outlier_radius / v) ** 3)
    min_nb = cfg.outlier_min_neighbours or max(1, int(round(cfg.outlier_fill * per_neighbourhood)))
    eps = cfg.dbscan_eps or cfg.dbscan_eps_voxels * v
    merge_distance = cfg.merge_distance or cfg.merge_radii * r
    params = CountParams(r, estimated, v, outlier_radius, min_nb, eps, cfg.dbscan_min_samples, merge_distance,
                         template_volume, vol_voxel, fill.value, instance_views=len(views.cameras) if views else 0,
                         instance_source=views.source if views else "")
    result = CountResult(0, np.empty((0, 3)), [], params, len(pts_in), 0, np.full(len(pts_in), -1))
    if len(pts) == 0:
        return result

    # 1. radius outlier removal (count includes the point itself)
    n_nb = cKDTree(pts).query_ball_point(pts, outlier_radius, return_length=True, workers=count_workers(cfg)) - 1
    keep = np.flatnonzero(n_nb >= min_nb)
    result.n_after_outliers = len(keep)
    if len(keep) == 0:
        return result
    kept = pts[keep]
    # 2. DBSCAN
    labels = dbscan(kept, eps, cfg.dbscan_min_samples)
    n = int(labels.max()) + 1
    # 3. merge fragments of one fruit
    single_extent = 2 * template.semi_axes.max() * (1 + fruit.size_spread)
    r_lo, r_hi = radius_bounds(template, fruit)
    labels, merged = _merge_fragments(kept, labels, n, merge_distance,
                                      cfg.merge_max_extent_radii * template.semi_axes.max(), single_extent, r_lo, r_hi,
                                      fill)
    # 4. volume and extent test
    groups = []  # (label, point indices into kept, volume, extent, what the test says: pruned | single | multi)
    for j, idx in members_of(labels).items():  # ascending labels
        p = kept[idx]
        vol = volume_of(p, cfg.volume, vol_voxel)
        ext = principal_extent(p)
        ratio = vol / template_volume if template_volume > 0 else 0.0
        if len(p) < cfg.min_points or ratio < cfg.prune_volume_ratio:
            test = PRUNED
        elif ratio > cfg.multi_volume_ratio or ext > cfg.multi_extent_radii * template.semi_axes.max():
            test = MULTI
        else:
            test = SINGLE
        groups.append((j, idx, vol, ext, test))
    # what one fruit's points score against its template in this cloud: the residual a split must beat
    gain = cfg.split_gain_solid if fill == Fill.solid else cfg.split_gain_surface
    singles = [idx for _, idx, _, _, test in groups if test == SINGLE]
    picked = evenly_spaced(len(singles), SINGLE_SCORE_SAMPLE)
    one_fruit = (float(np.median([single_score(kept[singles[i]], template, cfg, fruit) for i in picked]))
                 if gain > 0 and len(singles) >= SINGLE_SCORE_MIN else 0.0)
    margin = max(cfg.tie_voxels * v, gain * one_fruit)
    params.single_score = one_fruit
    keep_share = cfg.keep_seen_share_solid if fill == Fill.solid else cfg.keep_seen_share_surface
    if views is not None and keep_share > 0:
        params.kept_by_views = keep_seen_small(groups, kept, views, v, template_volume, cfg.keep_seen_volume_ratio,
                                               keep_share, cfg.min_points)
    # 5. split: an upper bound on k from both measures keeps each search short
    k_caps = {j: int(min(cfg.max_k, max(2, math.ceil(max(vol / template_volume if template_volume > 0 else 0.0,
                                                          ext / single_extent) * K_CAP_MARGIN) + 1)))
              for j, _, vol, ext, test in groups if test == MULTI}
    multi = [(j, idx) for j, idx, _, _, test in groups if test == MULTI]
    evidence = instance_evidence([kept[idx] for _, idx in multi], kept, views, v, template) if views else None
    jobs = [(kept[idx], k_caps[j], evidence[n] if evidence else None) for n, (j, idx) in enumerate(multi)]
    # ids cut from masks lean to fewer fruit: they join fruit whose silhouettes the cut could not tell apart. The
    # shape breaks their ties only where its upright template fits a fruit in any orientation
    ties_to_shape = (views is not None and views.source == "masks" and cfg.instance_mask_ties_to_shape
                     and template_is_round(template, fruit))
    splits = iter(split_clusters(jobs, template, cfg, fruit, margin, ties_to_shape))
    # 6. prune, and the clusters in label order
    centres, clusters = [], []
    out_labels = np.full(len(pts), -1)  # per counted point: index into clusters
    for j, idx, vol, ext, test in groups:
        p = kept[idx]
        if test == PRUNED:
            clusters.append(Cluster(PRUNED, 0, len(p), vol, ext, math.nan, np.empty((0, 3))))
            out_labels[keep[idx]] = len(clusters) - 1
            continue
        if test == MULTI:
            k, c, score, _, by_views = next(splits)
            params.split_by_views += by_views
            kind = MULTI if k > 1 else (MERGED if j in merged else SINGLE)
        else:
            k, c, score = 1, fruit_centre(p, fill, r_lo, r_hi)[None], math.nan
            kind = MERGED if j in merged else SINGLE
        clusters.append(Cluster(kind, k, len(p), vol, ext, score, c))
        centres.append(c)
        out_labels[keep[idx]] = len(clusters) - 1
    result.centres = np.concatenate(centres) if centres else np.empty((0, 3))
    result.count = len(result.centres)
    result.clusters = clusters
    result.labels = out_labels[to_coarse]  # per input point
    return result
