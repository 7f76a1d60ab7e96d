"""The views' fruit instances in the count: which id a cloud point shows, how a partition agrees with the views,
and that the views, where they say enough, decide how many fruit a cluster holds."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster

from fruitsplat.capture import Cameras
from fruitsplat.cloud import Fill
from fruitsplat.count import CountConfig, FruitConfig, count_fruit
import fruitsplat.count.cascade as cascade
from fruitsplat.count.split import split_cluster
from fruitsplat.count.config import InstanceSource
from fruitsplat.count.instances import (InstanceViews, agreement, agreement_and_halves, halves_agreement,
                                        instance_tree, point_labels, views_halves, visible_points)
from fruitsplat.count.templates import make_template
from fruitsplat.errors import ConfigError
from fruitsplat.frames import look_at_c2w
from fruitsplat.pipeline import instance_views
from fruitsplat.segment.instances import MASK_THRESHOLD, mask_instances, view_instances
from fruitsplat.synth.clouds import cloud_from_fruit, with_points
from scenes import small_capture

R = 0.04
V = R / 8


def orbit(n: int, target: np.ndarray, distance: float, size: int = 96, focal: float = 160.0) -> Cameras:
    """n cameras on a ring around `target`, a little above it, looking at it."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = target + distance * np.stack([np.cos(angles), np.sin(angles), np.full(n, 0.4)], 1)
    c2w = np.stack([look_at_c2w(e, target) for e in eyes])
    return Cameras(c2w, focal, focal, size / 2, size / 2, size, size)


def sphere_instances(cams: Cameras, centres: np.ndarray, radii: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(N, H, W) int32: per pixel the id of the first sphere its ray meets (0: none), by ray casting."""
    out = np.zeros((len(cams), cams.height, cams.width), np.int32)
    for i in range(len(cams)):
        origins, dirs = cams.rays(i)
        best = np.full(len(dirs), np.inf)
        hit = np.zeros(len(dirs), np.int32)
        for c, r, fid in zip(centres, radii, ids):
            oc = origins - c
            b = (oc * dirs).sum(1)
            disc = b**2 - ((oc**2).sum(1) - r**2)
            t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
            closer = (t > 0) & (t < best)
            best[closer], hit[closer] = t[closer], fid
        out[i] = hit.reshape(cams.height, cams.width)
    return out


def test_visible_points_fall_in_the_pixels_the_cameras_project_them_to():
    """With nothing in front, every point in view is seen, at the pixel and depth of the cameras' own (float64)
    projection, on the last row and column too; points behind a camera or past an edge are not."""
    target = np.array([0.3, -0.2, 1.0])
    cams = orbit(5, target, 2.0, size=64)
    rng = np.random.default_rng(3)
    for i in range(len(cams)):
        u = np.r_[rng.integers(0, 64, 40), 63, 0]
        v = np.r_[rng.integers(0, 64, 40), 0, 63]
        o, d = cams.rays_at(i, u + 0.5, v + 0.5)
        depth = rng.uniform(0.5, 3.0, len(u))
        ahead = o + depth[:, None] * d
        behind = o[:2] - d[:2]
        # half a pixel past the right edge and past the left one (where truncation is not the floor)
        past = np.vstack([np.add(*cams.rays_at(i, np.array([x]), np.array([3.5]))) for x in (64.5, -0.5)])
        points = np.vstack([ahead, behind, past])
        views = InstanceViews(cams.subset([i]), np.zeros((1, 64, 64), np.int32))
        [(_, seen, pix, z)] = visible_points(views, np.empty((0, 3)), points, 0.0)
        assert seen.tolist() == [True] * len(ahead) + [False] * 4
        assert pix[: len(ahead)].tolist() == (v * 64 + u).tolist()
        _, _, _, z_ref = cams.pixels(i, ahead)
        np.testing.assert_allclose(z[: len(ahead)], z_ref, rtol=1e-5)


def test_pair_agreement_is_one_for_the_fruit_and_lower_for_a_merge_or_a_split():
    # six points of fruit A (ids 1 and 7 in the two views: ids need not agree across views) and four of fruit B
    labels = np.array([[1, 7]] * 6 + [[2, 3]] * 4)
    fruit = np.array([0] * 6 + [1] * 4)
    assert agreement(fruit, labels) == (1.0, 15 + 6 + 15 + 6)
    merged = agreement(np.zeros(10, int), labels)[0]
    split = agreement(np.array([0, 0, 0, 2, 2, 2, 1, 1, 1, 1]), labels)[0]
    assert merged < 0.7 and split < 0.8
    # a point no view shows as fruit is no evidence either way
    unseen = np.vstack([labels, [[0, 0]]])
    assert agreement(np.append(fruit, 5), unseen)[0] == 1.0


def test_a_point_shows_its_pixels_id_unless_another_fruit_is_in_front_or_the_fruit_spans_a_pixel():
    cams = orbit(1, np.zeros(3), 1.0)
    eye = cams.centres[0]
    front = np.zeros((1, 3))
    behind = eye + (front - eye) * 1.2  # on the same ray, 0.2 world units further
    beside = np.array([[0.0, 0.0, 0.05]])
    uv = np.floor(np.concatenate([cams.project(0, p)[0] for p in (front, beside)])).astype(int)
    labels = np.zeros((1, cams.height, cams.width), np.int32)
    labels[0, uv[0, 1], uv[0, 0]] = 4
    labels[0, uv[1, 1], uv[1, 0]] = 9
    views = InstanceViews(cams, labels)
    occluders, points = np.concatenate([front, beside]), np.concatenate([front, behind, beside])
    shown = point_labels(views, occluders, points, 2 * V, R, np.pi * R**2)  # R spans 6 px here
    assert shown[:, 0].tolist() == [4, 0, 9]
    # a fruit a pixel wide: every id read is an edge's, so none is read
    assert not point_labels(views, occluders, points, 2 * V, R / 8, np.pi * R**2 / 64).any()


def test_an_id_over_more_pixels_than_a_fruit_covers_is_no_evidence_where_ids_are_cut_from_masks():
    """A fruit of radius R about a world unit away covers some 110 pixels here. An id cut from a mask over 100 of
    them is read; one over 144 is more than one fruit, and shows none; a dataset's own ids are all read."""
    cams = orbit(1, np.zeros(3), 1.0)
    u, v = np.floor(cams.project(0, np.zeros((1, 3)))[0][0]).astype(int)
    point = np.zeros((1, 3))
    assert CountConfig().instance_max_id_area == 1.0  # the pixel counts below are set against one silhouette
    for half, shown in ((5, 4), (6, 0)):
        labels = np.zeros((1, cams.height, cams.width), np.int32)
        labels[0, v - half : v + half, u - half : u + half] = 4
        cut = InstanceViews(cams, labels, max_id_area=1.0)
        silhouette = np.pi * R**2
        assert point_labels(cut, point, point, 2 * V, R, silhouette)[0, 0] == shown
        assert point_labels(InstanceViews(cams, labels), point, point, 2 * V, R, silhouette)[0, 0] == 4


def disc(shape: tuple[int, int], centre: tuple[float, float], radius: float) -> np.ndarray:
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    return (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= radius**2


def test_mask_instances_cut_touching_silhouettes_and_keep_each_convex_one_whole():
    """Two touching discs of different sizes and a tilted ellipse twice as long as wide: three ids, each covering
    its own shape; two discs whose centres lie closer than the cores can tell apart (under 1.05 r at 0.85) stay one."""
    shape = (96, 96)
    rows, cols = np.mgrid[:96, :96]
    a, b, t = 18.0, 9.0, np.radians(30)
    x, y = (cols - 60) * np.cos(t) + (rows - 70) * np.sin(t), -(cols - 60) * np.sin(t) + (rows - 70) * np.cos(t)
    shapes = [disc(shape, (25, 20), 12), disc(shape, (25, 40), 8), (x / a) ** 2 + (y / b) ** 2 <= 1]
    mask = np.any(shapes, axis=0).astype(np.float32) * 0.8  # a soft mask: fruit where at least half is
    ids = view_instances(mask, CountConfig().instance_core)
    owners = [np.bincount(ids[s]).argmax() for s in shapes]
    assert len(set(owners)) == 3 and 0 not in owners and len(np.unique(ids[ids > 0])) == 3
    for s, owner in zip(shapes, owners):
        assert (ids[s] == owner).mean() >= 0.95
    overlapping = (disc(shape, (50, 40), 12) | disc(shape, (50, 51), 12)).astype(np.float32)
    apart = (disc(shape, (50, 40), 12) | disc(shape, (50, 54), 12)).astype(np.float32)
    core = CountConfig().instance_core
    assert [len(np.unique(ids)) - 1 for ids in mask_instances(np.stack([overlapping, apart]), core)] == [1, 2]
    assert not view_instances(np.zeros(shape, np.float32), core).any()


def test_the_views_instances_decide_how_many_fruit_a_cluster_holds():
    """Two touching fruit: views that show two instances keep them two; the same cloud with views showing one
    instance over both (one fruit, as far as they can tell) counts one; views that show no fruit leave it to
    the shape."""
    centres = np.array([[0.0, 0.0, 0.0], [2 * R, 0.0, 0.0]])
    semi = np.full((2, 3), R)
    cloud = cloud_from_fruit(centres, semi, V)
    cams = orbit(12, centres.mean(0), 0.6)
    two = sphere_instances(cams, centres, semi[:, 0], np.array([1, 2]))
    fruit, cfg = FruitConfig(radius=R), CountConfig()
    shape = count_fruit(cloud, fruit, cfg)
    as_two = count_fruit(cloud, fruit, cfg, views=InstanceViews(cams, two))
    as_one = count_fruit(cloud, fruit, cfg, views=InstanceViews(cams, np.minimum(two, 1)))
    blind = count_fruit(cloud, fruit, cfg, views=InstanceViews(cams, np.zeros_like(two)))
    assert [c.kind for c in shape.clusters] == ["multi"]  # one cluster the shape splits
    assert (shape.count, as_two.count, as_one.count, blind.count) == (2, 2, 1, 2)
    np.testing.assert_array_equal(blind.centres, shape.centres)
    # ids cut from the views' masks tell the two apart; one id over both, more pixels than a fruit, is no evidence
    cut = count_fruit(cloud, fruit, cfg, views=InstanceViews(cams, mask_instances(two > 0, cfg.instance_core),
                                                                max_id_area=cfg.instance_max_id_area))
    merged = count_fruit(cloud, fruit, cfg, views=InstanceViews(cams, np.minimum(two, 1),
                                                                   max_id_area=cfg.instance_max_id_area))
    assert cut.count == 2 and cut.params.split_by_views == 1
    assert merged.count == 2 and merged.params.split_by_views == 0


def test_a_tie_between_mask_ids_one_fruit_and_the_shapes_two_goes_to_the_shape():
    """Two touching fruit that a third of the views show as one id (their silhouettes joined) and the rest as two:
    the views' agreement with two groups is within INSTANCE_TIE of one group's. Ids cut from masks lean to joining
    fruit, so there the shape, which sees two, decides; the same ids as a dataset's maps keep the views' one. Where
    half the views show one id the views say one, and one it stays."""
    centres = np.array([[0.0, 0.0, 0.0], [2 * R, 0.0, 0.0]])
    semi = np.full((2, 3), R)
    cloud = cloud_from_fruit(centres, semi, V)
    cams = orbit(12, centres.mean(0), 0.6)
    two = sphere_instances(cams, centres, semi[:, 0], np.array([1, 2]))
    fruit = FruitConfig(radius=R)
    counts = {}
    for joined in (4, 6):
        ids = two.copy()
        ids[:joined] = np.minimum(two[:joined], 1)
        # an id over both fruit stays evidence here: the test is about the tie, not the id's area
        for source, max_id_area in (("masks", 2.5), ("files", None)):
            for ties_to_shape in (True, False):
                cfg = CountConfig(instance_mask_ties_to_shape=ties_to_shape)
                views = InstanceViews(cams, ids, max_id_area=max_id_area)
                counts[joined, source, ties_to_shape] = count_fruit(cloud, fruit, cfg, views=views).count
    assert counts == {(4, "masks", True): 2, (4, "masks", False): 1, (4, "files", True): 1, (4, "files", False): 1,
                      (6, "masks", True): 1, (6, "masks", False): 1, (6, "files", True): 1, (6, "files", False): 1}


@pytest.mark.parametrize("axes, source, ties", [([1.0, 1.0, 1.0], "masks", True), ([0.9, 0.9, 1.0], "masks", True),
                                               ([0.75, 0.75, 1.0], "masks", False), ([1.0, 1.0, 1.0], "files", False)])
def test_only_a_round_template_breaks_the_ties_of_mask_ids(monkeypatch, axes, source, ties):
    """The shape breaks the ties of ids cut from masks only where its upright template is round within the fruit's
    size spread (0.2): an apple's or a plum's (0.9), not a lemon's (0.75), which splits lemons hanging at a slant.
    A dataset's exact maps never give their ties to the shape."""
    centres = np.array([[0.0, 0.0, 0.0], [2 * R, 0.0, 0.0]])
    semi = np.full((2, 3), R)
    cams = orbit(12, centres.mean(0), 0.6)
    views = InstanceViews(cams, sphere_instances(cams, centres, semi[:, 0], np.array([1, 2])),
                          max_id_area=2.5 if source == "masks" else None)
    passed = []
    split_clusters = cascade.split_clusters

    def recording(jobs, template, cfg, fruit, margin, ties_to_shape):
        passed.append(ties_to_shape)
        return split_clusters(jobs, template, cfg, fruit, margin, ties_to_shape)

    monkeypatch.setattr(cascade, "split_clusters", recording)
    count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R, axes=axes), CountConfig(), views=views)
    assert passed == [ties]
    template = make_template(FruitConfig(radius=R, axes=axes), R, V, Fill.surface)
    assert cascade.template_is_round(template, FruitConfig(axes=axes)) == (axes[0] >= 0.8)


def test_the_split_follows_the_boundary_the_views_show_where_position_shows_none():
    """A blurred solid with no neck between its two fruit (an ellipsoid 4 R long), whose views show a small fruit
    at one end and a large one at the other: position alone cuts it in the middle, the views' own partition where
    they put the boundary, and k-means must not move it back."""
    grid = np.arange(-2 * R, 2 * R + V / 2, V)
    cube = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
    points = cube[((cube / [2 * R, R, R]) ** 2).sum(1) <= 1]
    small = points[:, 0] < -0.5 * R
    evidence = np.flatnonzero(np.random.default_rng(0).random(len(points)) < 0.1)
    labels = np.where(small[evidence], 1, 2)[:, None] * np.ones(6, np.int32)  # six views that agree
    fruit, cfg = FruitConfig(radius=R), CountConfig()
    template = make_template(fruit, R, V, Fill.solid)
    split = split_cluster(points, template, cfg, fruit, 0.0, 3, (evidence, labels))
    k, centres, by_views = split.k, split.centres, split.by_views
    assert by_views and k == 2
    expected = np.stack([points[small].mean(0), points[~small].mean(0)])
    np.testing.assert_allclose(np.sort(centres[:, 0]), expected[:, 0], atol=V)


def test_a_split_that_only_one_half_of_the_views_supports_is_refused():
    """An ellipsoid 4 R long that the even views show as two fruit and the odd views, seeing fewer of its points,
    as one: over all views two groups agree better than one, but the odd views disagree, so it stays one; where the
    odd views show the same two fruit, it is split."""
    grid = np.arange(-2 * R, 2 * R + V / 2, V)
    cube = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
    points = cube[((cube / [2 * R, R, R]) ** 2).sum(1) <= 1]
    rng = np.random.default_rng(1)
    evidence = np.flatnonzero(rng.random(len(points)) < 0.1)
    left = points[evidence, 0] < 0
    labels = np.zeros((len(evidence), 8), np.int32)
    labels[:, 0::2] = np.where(left, 1, 2)[:, None]
    sparse_odd = rng.random(len(evidence)) < 0.3  # the odd views see a third of the points, all as one fruit
    labels[sparse_odd, 1::2] = 1
    fruit, cfg = FruitConfig(radius=R), CountConfig()
    template = make_template(fruit, R, V, Fill.solid)
    halves = left.astype(int)
    assert agreement(halves, labels)[0] > agreement(np.zeros_like(halves), labels)[0] + 0.1
    split = split_cluster(points, template, cfg, fruit, 0.0, 3, (evidence, labels))
    k, by_views = split.k, split.by_views
    assert by_views and k == 1
    labels[sparse_odd, 1::2] = np.where(left[sparse_odd], 1, 2)[:, None]
    split = split_cluster(points, template, cfg, fruit, 0.0, 3, (evidence, labels))
    k, by_views = split.k, split.by_views
    assert by_views and k == 2


def test_a_partition_copying_its_views_edge_noise_scores_well_only_on_those_views():
    """Six points of one fruit; in the even views the last two read a neighbour's id at the fruit's edge, in the
    odd views the first two do. A partition built from either half splits off the points that half got wrong and
    agrees better with that half than with none, but not with the other half: held out, it scores under one group."""
    labels = np.array([[1, 1, 1, 1]] * 2 + [[1, 1, 1, 1]] * 2 + [[2, 1, 2, 1]] * 2)  # (6 points, 4 views)
    labels[:2, 1::2] = 2
    from_even = np.array([0, 0, 0, 0, 1, 1])
    from_odd = np.array([1, 1, 0, 0, 0, 0])
    even, odd = views_halves(labels)
    one = np.zeros(6, int)
    assert agreement(from_even, even)[0] > agreement(one, even)[0]
    assert agreement(from_odd, odd)[0] > agreement(one, odd)[0]
    assert sum(halves_agreement(from_odd, from_even, labels)) < sum(halves_agreement(one, one, labels))
    # a partition built without the views: its agreement with all of them comes from the halves' pair counts
    for groups in (one, from_even, from_odd):
        assert agreement_and_halves(groups, labels) == (agreement(groups, labels)[0],
                                                        halves_agreement(groups, groups, labels))


def test_the_views_partition_tree_groups_what_the_views_show_as_one_fruit_before_what_lies_closer():
    """Four points on a rectangle R wide and 2 R high: the views show the left pair and the right pair as two
    fruit, so the tree's two groups are those pairs, though the top pair and the bottom pair lie closer. With no
    view showing them, position alone groups the closer pairs."""
    points = np.array([[0.0, 0.0, 0.0], [0.0, 2 * R, 0.0], [R, 0.0, 0.0], [R, 2 * R, 0.0]])
    labels = np.array([[1, 5, 2]] * 2 + [[2, 6, 3]] * 2)  # three views, ids their own in each
    groups = fcluster(instance_tree(points, labels, reach=4 * R, prior_views=2.0), 2, criterion="maxclust")
    assert groups[0] == groups[1] != groups[2] == groups[3]
    blind = fcluster(instance_tree(points, np.zeros_like(labels), reach=4 * R, prior_views=2.0), 2, "maxclust")
    assert blind[0] == blind[2] != blind[1] == blind[3]


def test_a_dataset_without_instance_maps_reads_ids_cut_from_its_masks_unless_they_are_required():
    capture = small_capture()
    views = instance_views(capture, CountConfig())  # auto: no maps to read, so the masks' ids
    assert views is not None and views.max_id_area == CountConfig().instance_max_id_area and views.source == "masks"
    np.testing.assert_array_equal(views.labels > 0, capture.masks >= MASK_THRESHOLD)
    assert instance_views(capture, CountConfig(instances=InstanceSource.none)) is None
    with pytest.raises(ConfigError, match="count.instances=files"):
        instance_views(capture, CountConfig(instances=InstanceSource.files))
    assert instance_views(replace(capture, masks=None), CountConfig()) is None  # nothing to cut: the shape decides
    with pytest.raises(ConfigError, match="count.instances=masks"):
        instance_views(replace(capture, masks=None), CountConfig(instances=InstanceSource.masks))


def test_a_small_solid_cluster_is_one_fruit_where_its_views_see_fruit_and_pruned_where_they_see_none():
    """Six whole solid fruit, and two solid caps of a seventh's size, each under the prune volume: one where the
    views show a fruit (the part of a hidden fruit they see), one where they show nothing (density on a leaf). With
    the views the first counts and the second is pruned; without them, with the rule off, or for shells (where the
    rule is off by default), both are."""
    whole = np.array([[x, y, 0.0] for x in (-6 * R, 0.0, 6 * R) for y in (-3 * R, 3 * R)])
    hidden, leaf = np.array([0.0, 9 * R, 0.0]), np.array([0.0, -9 * R, 0.0])
    cams = orbit(12, np.zeros(3), 0.8)
    labels = sphere_instances(cams, np.vstack([whole, hidden]), np.full(7, R), np.arange(1, 8))
    views, fruit, cfg = InstanceViews(cams, labels), FruitConfig(radius=R), CountConfig()

    def cloud(solid: bool):
        caps = [cloud_from_fruit(c[None], np.full((1, 3), R), V, view_dirs=np.array([[0.0, 0.0, 1.0]]), cap_cos=0.7,
                                 solid=solid).points for c in (hidden, leaf)]
        # a little under the radius, so the volume test calls them single fruit: the share those show sets the bar
        return with_points(cloud_from_fruit(whole, np.full((6, 3), 0.85 * R), V, solid=solid), np.concatenate(caps))

    seen = count_fruit(cloud(True), fruit, cfg, views=views)
    small = [c for c in seen.clusters if c.volume < cfg.prune_volume_ratio * seen.params.template_volume]
    assert len(small) == 2 and all(c.volume >= cfg.keep_seen_volume_ratio * seen.params.template_volume for c in small)
    assert seen.count == 7 and seen.params.kept_by_views == 1
    assert np.linalg.norm(seen.centres - hidden, axis=1).min() < R
    assert np.linalg.norm(seen.centres - leaf, axis=1).min() > 2 * R
    assert count_fruit(cloud(True), fruit, cfg).count == 6
    off = count_fruit(cloud(True), fruit, replace(cfg, keep_seen_share_solid=0.0), views=views)
    assert off.count == 6 and off.params.kept_by_views == 0
    shells = count_fruit(cloud(False), fruit, cfg, views=views)
    assert shells.count == 6 and shells.params.kept_by_views == 0
    assert count_fruit(cloud(False), fruit, replace(cfg, keep_seen_share_surface=0.75), views=views).count == 7
