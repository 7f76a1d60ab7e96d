"""One cluster holding several fruit -> how many fruit (k) and their centres: candidate partitions for each k (the
ward tree's and the views' own), the rule that chooses k (the shape's score, the views' agreement, their ties),
and the runner that splits every such cluster of a cloud, in parallel where that pays.

The candidates and the rule are apart, the way a densification strategy is apart from a rasterizer: `candidates`
says what each k would look like and how well the shape and the views like it; `choose_k` only compares them.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from fruitsplat.cloud import Fill
from fruitsplat.count.config import CountConfig, FruitConfig
from fruitsplat.count.geometry import HAUSDORFF_PERCENTILE, cap_template, fruit_centre, hausdorff, radius_bounds
from fruitsplat.count.instances import (agreement, agreement_and_halves, halves_agreement, instance_tree,
                                        views_halves)
from fruitsplat.count.templates import Template

WARD_SAMPLE = 1500  # points of a cluster the ward tree is built on
REFINE_STEPS = 3  # sphere k-means iterations after the ward split
INSTANCE_TIE = 0.02  # an extra fruit must raise the pair agreement by this much: ids at fruit edges are noisy
# with count.workers=0 the splits go to worker processes only past this many (points x fruit counts tried): they
# cost ~4 us each, so less work takes less time than starting the workers (~1 s on 2 cores)
POOL_MIN_WORK = 500_000

Evidence = tuple[np.ndarray, np.ndarray]  # indices (S,) into a cluster's points, their instance ids (S, N views)
SplitJob = tuple[np.ndarray, int, "Evidence | None"]  # points (M, 3), the largest k to try, evidence


@dataclass
class Partition:
    """k groups of a cluster's points."""

    labels: np.ndarray  # (M,) the group of each point
    centres: np.ndarray  # (k, 3) world units
    groups: list[np.ndarray]  # the points of each group


@dataclass
class Candidate:
    """What k fruit would look like: the partition standing for k, its shape score and the views' agreement."""

    k: int
    partition: Partition
    score: float  # robust Hausdorff distance to k template caps (world units)
    agreement: float  # with the views' fruit instances (-inf without them)
    halves: tuple[float, float]  # with each half of the views


@dataclass
class SplitResult:
    k: int
    centres: np.ndarray  # (k, 3) world units
    score: float  # the chosen k's score (inf where no k > 1 was valid and one fruit stands by default)
    scores: list[float]  # per k = 1..max_k, nan where k has no valid partition
    by_views: bool  # whether the views' instances chose k


@dataclass(frozen=True)
class SplitGeometry:
    """What a partition of one cluster must satisfy (groups large enough, centres as far apart as fruit can be)
    and how its shape is scored. The template's fill says whether the points are shells or solids."""

    points: np.ndarray  # (M, 3)
    template: Template
    r_lo: float
    r_hi: float
    min_sep: float  # world units between two fruit centres
    min_group: int  # points per group
    percentile: float  # of the robust Hausdorff distance

    @classmethod
    def of(cls, points: np.ndarray, template: Template, cfg: CountConfig, fruit: FruitConfig) -> "SplitGeometry":
        r_lo, r_hi = radius_bounds(template, fruit)
        radii = cfg.min_separation_radii_solid if template.fill == Fill.solid else cfg.min_separation_radii
        return cls(points, template, r_lo, r_hi, radii * r_lo, max(cfg.min_points, 3), HAUSDORFF_PERCENTILE)

    def centre_of(self, group: np.ndarray) -> np.ndarray:
        return fruit_centre(group, self.template.fill, self.r_lo, self.r_hi)

    def settle(self, labels: np.ndarray, k: int, refine: bool = True) -> Partition | None:
        """The k-partition `labels`, after k-means for spheres where `refine`; None where a group is too small or
        two centres are closer than fruit can be."""
        points = self.points
        groups = [points[labels == j] for j in range(k)]
        if any(len(g) < self.min_group for g in groups):
            return None
        centres = np.stack([self.centre_of(g) for g in groups])
        for _ in range(REFINE_STEPS if k > 1 and refine else 0):
            # each point goes to the surface (shells) or centre (solids) nearest to it
            dist = np.linalg.norm(points[:, None] - centres[None], axis=-1)
            near = (np.abs(dist - self.template.mean_radius) if self.template.fill == Fill.surface else dist).argmin(1)
            if np.array_equal(near, labels):
                break  # converged: the same groups would give the same centres
            groups = [points[near == j] for j in range(k)]
            if any(len(g) < self.min_group for g in groups):
                return None
            labels = near
            centres = np.stack([self.centre_of(g) for g in groups])
        if k > 1:
            sep = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
            np.fill_diagonal(sep, np.inf)
            if sep.min() < self.min_sep:
                return None
        return Partition(labels, centres, groups)

    def score(self, part: Partition) -> float:
        union = np.concatenate([cap_template(self.template.points, c, g) for c, g in zip(part.centres, part.groups)])
        return hausdorff(self.points, union, self.percentile)


class WardCuts:
    """One ward tree on a subsample serves every k (cut at k clusters), so the O(n²) linkage stays cheap; the
    other points join their nearest sub-cluster centroid."""

    def __init__(self, points: np.ndarray, max_k: int):
        from scipy.cluster.hierarchy import ward

        rng = np.random.default_rng(0)
        self.points = points
        self.sample = points if len(points) <= WARD_SAMPLE else points[rng.choice(len(points), WARD_SAMPLE,
                                                                                   replace=False)]
        self.tree = ward(self.sample) if max_k > 1 and len(self.sample) >= 2 else None

    def labels(self, k: int, min_group: int) -> np.ndarray | None:
        """(M,) labels of k groups; None where the subsample is too small or the tree's ties give fewer than k."""
        from scipy.cluster.hierarchy import fcluster

        if k == 1:
            return np.zeros(len(self.points), int)
        if len(self.sample) < k * min_group:
            return None
        sub = fcluster(self.tree, k, criterion="maxclust") - 1
        if sub.max() + 1 != k:
            return None
        means = np.stack([self.sample[sub == j].mean(0) for j in range(k)])
        return cKDTree(means).query(self.points)[1]


class ViewTrees:
    """The views' own partition trees of a cluster (`instance_tree`): of all views, of the even ones and of the odd
    ones, each cut at k groups and settled without k-means, which would pull the boundary between a large and a
    small fruit back to where position alone puts it."""

    def __init__(self, geo: SplitGeometry, evidence: Evidence, prior_views: float):
        shown = geo.points[evidence[0]]
        self.geo, self.evidence = geo, evidence
        self.trees = [instance_tree(shown, ids, 2 * geo.r_hi, prior_views)
                      for ids in (evidence[1], *views_halves(evidence[1]))]
        self.nearest = cKDTree(shown).query(geo.points)[1]  # every point joins its nearest evidence point's group

    def _cut(self, tree: np.ndarray, k: int) -> Partition | None:
        from scipy.cluster.hierarchy import fcluster

        sub = fcluster(tree, k, criterion="maxclust") - 1
        return self.geo.settle(sub[self.nearest], k, refine=False) if sub.max() + 1 == k else None

    def candidate(self, k: int) -> tuple[Partition, float, tuple[float, float]] | None:
        """The all-views tree's k groups, and the agreement of the halves' trees with the views they were not built
        from (`halves_agreement`): their mean and each; None where a tree has no valid k groups."""
        cuts = [self._cut(tree, k) for tree in self.trees]
        if any(c is None for c in cuts):
            return None
        halves = halves_agreement(cuts[2].labels[self.evidence[0]], cuts[1].labels[self.evidence[0]],
                                  self.evidence[1])
        return cuts[0], sum(halves) / 2, halves


def candidates(geo: SplitGeometry, max_k: int, evidence: Evidence | None, use_views: bool,
               prior_views: float) -> list[Candidate | None]:
    """For each k = 1..max_k the partition that stands for it (None: no valid one): the ward tree's, or the views'
    own where they agree with it better."""
    ward_cuts = WardCuts(geo.points, max_k)
    views = ViewTrees(geo, evidence, prior_views) if use_views and max_k > 1 else None
    out: list[Candidate | None] = []
    for k in range(1, max_k + 1):
        labels = ward_cuts.labels(k, geo.min_group)
        part = None if labels is None else geo.settle(labels, k)
        agree, halves = -math.inf, (-math.inf, -math.inf)
        if use_views and part is not None:
            agree, halves = agreement_and_halves(part.labels[evidence[0]], evidence[1])
        by_views = views.candidate(k) if views is not None and k > 1 else None
        if by_views is not None and by_views[1] > agree:
            part, agree, halves = by_views
        out.append(None if part is None else Candidate(k, part, geo.score(part), agree, halves))
    return out


def choose_k(cands: list[Candidate | None], one_fruit: np.ndarray, margin: float, use_views: bool,
             ties_to_shape: bool) -> tuple[Candidate | None, bool]:
    """The rule: (the chosen candidate, None for one fruit at `one_fruit` (1, 3); whether the views chose).

    By the shape: the k whose score a larger k does not lower by `margin` (world units). By the views: the k
    whose groups agree best with the instances, where a larger k must raise that agreement by INSTANCE_TIE and its
    agreement with each half of the views; a split that one half alone supports follows that half's ids at the
    fruit's edges. With `ties_to_shape`, a larger k that the shape chooses stands where its agreement is within
    INSTANCE_TIE of the views' choice: ids that lean to joining fruit cannot break that tie."""
    best, by_shape = None, None
    shape_score = math.inf
    best_agreement, best_halves, shape_agreement = -math.inf, (-math.inf, -math.inf), -math.inf
    for c in cands:
        if c is None:
            continue
        if c.score < shape_score - margin:
            by_shape, shape_score, shape_agreement = c, c.score, c.agreement
        if (use_views and c.agreement > best_agreement + (INSTANCE_TIE if c.k > 1 else 0.0)
                and all(h > b for h, b in zip(c.halves, best_halves))):
            best, best_agreement, best_halves = c, c.agreement, c.halves
    if not use_views:
        return by_shape, False
    k_best, k_shape = (best.k if best else 1), (by_shape.k if by_shape else 1)
    if ties_to_shape and k_shape > k_best and shape_agreement >= best_agreement - INSTANCE_TIE:
        return by_shape, True
    return best, True


def split_cluster(points: np.ndarray, template: Template, cfg: CountConfig, fruit: FruitConfig, margin: float,
                  max_k: int, evidence: Evidence | None = None, ties_to_shape: bool = False) -> SplitResult:
    """Best k in 1..max_k for one cluster's points (M, 3) (see `choose_k`). With `evidence` that holds at least
    cfg.instance_min_pairs pairs showing one fruit, the views choose; each k then has two candidate partitions,
    the ward tree's and the views' own (scored on views it was not built from), and the one that agrees better
    stands for it."""
    geo = SplitGeometry.of(points, template, cfg, fruit)
    use_views = (evidence is not None
                 and agreement(np.zeros(len(evidence[0]), int), evidence[1])[1] >= cfg.instance_min_pairs)
    one_fruit = geo.centre_of(points)[None]
    cands = candidates(geo, max_k, evidence, use_views, cfg.instance_prior_views)
    chosen, by_views = choose_k(cands, one_fruit, margin, use_views, ties_to_shape)
    scores = [math.nan if c is None else c.score for c in cands]
    if chosen is None:
        return SplitResult(1, one_fruit, math.inf, scores, by_views)
    return SplitResult(chosen.k, chosen.partition.centres, chosen.score, scores, by_views)


def _split_job(job: SplitJob, template: Template, cfg: CountConfig, fruit: FruitConfig,
               margin: float, ties_to_shape: bool) -> SplitResult:
    points, max_k, evidence = job
    return split_cluster(points, template, cfg, fruit, margin, max_k, evidence, ties_to_shape)


def split_clusters(jobs: list[SplitJob], template: Template, cfg: CountConfig, fruit: FruitConfig, margin: float,
                   ties_to_shape: bool) -> list[SplitResult]:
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
