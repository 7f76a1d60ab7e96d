"""Per-view fruit instance maps + cameras -> the instance each sampled cloud point shows in each view, how well
a partition of a cluster into fruit agrees with those instances, a partition tree that follows them, and how
often a cluster's points show fruit.

A view's instance ids only have to tell its own fruit apart: nothing here compares ids of two views. Two points
show one fruit in a view when both are visible there and carry the same id; a partition agrees with the views
when the points it puts together show one fruit and the points it puts apart show different ones. Pair counting
makes that one number (the pair F-measure), so it needs no matching of groups to ids.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.cluster.hierarchy import linkage
from scipy.spatial.distance import pdist, squareform

from fruitsplat.capture import Cameras


MIN_FRUIT_PIXELS = 2.0  # a view reads a fruit's ids only where its smallest semi-axis spans this many pixels


@dataclass
class InstanceViews:
    """Views whose pixels name the fruit instance they see (in the frame of the cloud being counted)."""

    cameras: Cameras
    labels: np.ndarray  # (N, H, W) int32: instance id per pixel, 0 where no fruit; ids need not agree across views
    # ids that may hold several fruit (cut from masks, segment.instances) are evidence only where they cover at most
    # this share of one fruit's silhouette at the point's depth; None: every id is one fruit (the dataset's maps)
    max_id_area: float | None = None

    @property
    def source(self) -> str:
        """Where the ids came from (count.instances): cut from masks where they may hold several fruit, else files."""
        return "files" if self.max_id_area is None else "masks"


def visible_points(views: InstanceViews, occluders: np.ndarray, points: np.ndarray, depth_tolerance: float,
                   chunk: int = 1_000_000):
    """Per view i: (i, seen (S,) bool, flat pixel index (S,), depth (S,)) of `points` (S, 3), seen where the point
    is in view and nothing of `occluders` (M, 3), the fruit cloud, lies more than `depth_tolerance` (world units
    along the optical axis) in front of it there. Leaves are not in the cloud, so a seen point may still be
    hidden by one."""
    cams = views.cameras
    n, h, w = views.labels.shape
    # float32 relative to the cloud's centre: a pixel's projection needs far less than float32's precision there,
    # and the projections of every view are most of the cost
    origin = occluders.mean(0) if len(occluders) else np.zeros(3)
    occluders = (occluders - origin).astype(np.float32)
    points = (points - origin).astype(np.float32)
    for i in range(n):
        w2c = np.linalg.inv(cams.c2w[i])
        cam = (w2c[:3, :3].astype(np.float32), (w2c[:3, :3] @ origin + w2c[:3, 3]).astype(np.float32),
               np.float32([cams.fx[i], cams.fy[i], cams.cx[i], cams.cy[i]]))
        depth = np.full(h * w, np.inf, np.float32)
        for start in range(0, len(occluders), chunk):
            pix, z = _pixels(cam, occluders[start : start + chunk], w, h)
            inside = pix >= 0
            np.minimum.at(depth, pix[inside], z[inside])
        pix, z = _pixels(cam, points, w, h)
        yield i, (pix >= 0) & (z <= depth[np.maximum(pix, 0)] + depth_tolerance), pix, z


def point_labels(views: InstanceViews, occluders: np.ndarray, points: np.ndarray, depth_tolerance: float,
                 fruit_size: float, silhouette: float, chunk: int = 1_000_000) -> np.ndarray:
    """(S, N) int32: the instance id each of `points` (S, 3) shows in each view, 0 where it shows none.

    A point shows its pixel's id where it is seen (`visible_points`): a fruit seen through the gap between two
    others must not take the front one's id. Where a leaf hides a fruit the pixel's id is 0, which counts as no
    evidence. Nor does a view where a length of `fruit_size` (world units, the fruit's smallest semi-axis) at the
    point's depth spans fewer than MIN_FRUIT_PIXELS: there every pixel of the fruit is within a pixel of its edge,
    and an exported point a voxel off the true surface reads its neighbour's id or none. Where the views' ids may
    hold several fruit (`InstanceViews.max_id_area`), an id whose pixels outnumber that share of `silhouette`
    (world units², one fruit's largest silhouette) at the point's depth shows no fruit: it is two fruit the mask
    could not cut, or one fruit with another's edge, and reading it would join them."""
    cams = views.cameras
    out = np.zeros((len(points), len(views.labels)), np.int32)
    for i, seen, pix, z in visible_points(views, occluders, points, depth_tolerance, chunk):
        seen &= min(cams.fx[i], cams.fy[i]) * fruit_size >= MIN_FRUIT_PIXELS * z
        ids = views.labels[i].reshape(-1)[pix[seen]]
        if views.max_id_area is not None:
            pixels = np.bincount(views.labels[i].reshape(-1))[ids]
            ids[pixels > views.max_id_area * silhouette * cams.fx[i] * cams.fy[i] / z[seen] ** 2] = 0
        out[seen, i] = ids
    return out


def fruit_shares(views: InstanceViews, occluders: np.ndarray, clusters: list[np.ndarray], depth_tolerance: float,
                 sample: int) -> np.ndarray:
    """(C,) per cluster (M_i, 3): of the (point, view) pairs where one of a fixed random sample of up to `sample` of
    its points is seen (`visible_points`), the share whose pixel shows a fruit; 0 for a cluster no view sees. Leaves
    are not in the cloud and hide part of every fruit, so even a fruit's share is well under 1: compare clusters of
    one cloud with each other."""
    if not clusters:
        return np.zeros(0)
    rng = np.random.default_rng(0)
    points = [c[rng.choice(len(c), min(len(c), sample), replace=False)] for c in clusters]
    owner = np.repeat(np.arange(len(points)), [len(p) for p in points])
    seen_n, fruit_n = np.zeros(len(owner)), np.zeros(len(owner))
    for i, seen, pix, _ in visible_points(views, occluders, np.concatenate(points), depth_tolerance):
        seen_n += seen
        fruit_n += seen & (views.labels[i].reshape(-1)[np.maximum(pix, 0)] > 0)
    return np.bincount(owner, fruit_n, len(points)) / np.maximum(np.bincount(owner, seen_n, len(points)), 1)


def _pixels(cam: tuple[np.ndarray, np.ndarray, np.ndarray], points: np.ndarray, w: int,
            h: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel index (-1 outside the image or behind the camera) and depth of points (M, 3) in the view
    cam = (rotation (3, 3), translation (3,), (fx, fy, cx, cy)), OpenCV convention."""
    rot, t, (fx, fy, cx, cy) = cam
    # camera coordinates as three contiguous rows, updated in place: every view projects the whole cloud, and
    # strided columns and temporaries made this 2.4 times slower (800k points: 19 ms a view, alone on 2 cores)
    p = rot @ points.T
    p += t[:, None]
    u, v, z = p
    with np.errstate(divide="ignore", invalid="ignore"):
        u *= fx
        u /= z
        u += cx
        v *= fy
        v /= z
        v += cy
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix = v.astype(np.int64)  # truncation is the floor where inside (u, v >= 0); the rest is overwritten
        pix *= w
        pix += u.astype(np.int64)
    pix[~inside] = -1
    return pix, z


def _shown(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The entries of ids (S, N) that show a fruit: their points (E,), views (E,) and one int64 key per (view, id)
    (E,), which ids of two views never share."""
    rows, views = np.nonzero(labels > 0)
    ids = labels[rows, views].astype(np.int64)
    return rows, views, views * (int(ids.max(initial=0)) + 1) + ids


def instance_tree(points: np.ndarray, labels: np.ndarray, reach: float, prior_views: float) -> np.ndarray:
    """Average-linkage tree (scipy's (S - 1, 4) linkage matrix) of points (S, 3) with their ids (S, N) from
    `point_labels`, by how often the views show two points as one fruit: a pair's distance is one minus the share
    of the views showing both as fruit that show them as the same fruit. `prior_views` views' worth of what their
    positions say (one fruit at one spot, never at `reach` world units apart or more) join that share, so a pair
    few views show together follows its distance. Cut at k groups it gives the k fruit the views tell apart, where
    a split by position alone can cut the larger of two touching fruit and join the smaller to its neighbour."""
    rows, views, id_key = _shown(labels)
    # one column per (view, id): a pair shares a column where a view shows both as that fruit
    keys = np.unique(id_key, return_inverse=True)[1]
    shows = sparse.csr_matrix((np.ones(len(rows)), (rows, keys)), shape=(len(points), int(keys.max(initial=-1)) + 1))
    seen = sparse.csr_matrix((np.ones(len(rows)), (rows, views)), shape=labels.shape)
    same, both = (shows @ shows.T).toarray(), (seen @ seen.T).toarray()
    near = np.clip(1 - squareform(pdist(points)) / reach, 0, 1)
    distance = 1 - (same + prior_views * near) / (both + prior_views)
    np.fill_diagonal(distance, 0)
    return linkage(squareform(distance, checks=False), "average")


def views_halves(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ids (S, N) of the even views and of the odd ones: two disjoint sets of views to build and score on."""
    return labels[:, 0::2], labels[:, 1::2]


def halves_agreement(on_even: np.ndarray, on_odd: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """(`agreement` of groups `on_even` (S,) with the even views' ids (S, N) (`views_halves`), of groups `on_odd`
    with the odd views'). For a partition built from the views, which has a version from each half: each is scored
    on the half it was not built from (the odd half's on the even views), since a partition fitted to its views'
    noisy edge ids agrees a little with those views whatever the fruit are. A partition built without the views
    is scored by `agreement_and_halves`."""
    even, odd = views_halves(labels)
    return agreement(on_even, even)[0], agreement(on_odd, odd)[0]


def pair_counts(groups: np.ndarray, labels: np.ndarray) -> tuple[int, int, int]:
    """Over all views, pairs of points that (show one fruit and share a group, show one fruit, share a group),
    counting only points that show a fruit in that view. groups (S,) int, labels (S, N) from point_labels."""
    rows, views, id_key = _shown(labels)
    if len(rows) == 0:
        return 0, 0, 0
    grp = groups[rows].astype(np.int64)
    # one int64 key per (view, id, group) and per (view, group): groups are small, views few
    g_max = int(grp.max()) + 1

    def pairs(key: np.ndarray) -> int:
        _, n = np.unique(key, return_counts=True)
        return int((n * (n - 1) // 2).sum())

    return pairs(id_key * g_max + grp), pairs(id_key), pairs(views * g_max + grp)


def _f_measure(both: int, same_fruit: int, same_group: int) -> float:
    """The pair F-measure of `pair_counts`, 0 where no pair shows one fruit or shares a group."""
    total = same_fruit + same_group
    return 2 * both / total if total else 0.0


def agreement(groups: np.ndarray, labels: np.ndarray) -> tuple[float, int]:
    """(pair F-measure in [0, 1], pairs of points that show one fruit): 1 when the groups are exactly the fruit
    the views show. A split of one fruit loses pairs that show it (recall); a group over two fruit gains pairs
    that show different ones (precision)."""
    counts = pair_counts(groups, labels)
    return _f_measure(*counts), counts[1]


def agreement_and_halves(groups: np.ndarray, labels: np.ndarray) -> tuple[float, tuple[float, float]]:
    """`agreement` of groups (S,) with all the views' ids (S, N) and `halves_agreement` of the same groups, from
    one count per half: pairs are counted view by view, so all the views' counts are the halves' sums."""
    halves = [pair_counts(groups, ids) for ids in views_halves(labels)]
    return _f_measure(*map(sum, zip(*halves))), (_f_measure(*halves[0]), _f_measure(*halves[1]))

