from pathlib import Path

import numpy as np
import pytest
import torch

from fruitsplat.backends.base import Field
from fruitsplat.capture import ROI
from fruitsplat.errors import ConfigError
from fruitsplat.count import CountConfig, Fill, FruitConfig, count_fruit, estimate_radius
from fruitsplat.evaluate import match_hungarian
from fruitsplat.cloud import FruitCloud, load_cloud, save_cloud
from fruitsplat.export import ExportConfig, export_fruit_cloud, grid_axes, occupied_bricks
from fruitsplat.frames import Similarity
from fruitsplat.synth.clouds import cloud_from_fruit, uniform_outliers, with_points
from fruit_layouts import layout

R = 0.04
V = R / 8


def check(result, centres, tol_radii=0.35):
    m = match_hungarian(result.centres, centres, gate=tol_radii * R)
    assert result.count == len(centres), f"counted {result.count}, truth {len(centres)}; kinds {result.kinds()}"
    assert m.tp == len(centres), f"only {m.tp}/{len(centres)} centres within {tol_radii} r"


class SpheresField(Field):
    """Analytic field: density 50/unit inside any sphere, fruit_prob 1 there, 0 elsewhere."""

    fill = Fill.solid

    def __init__(self, centres, radii):
        self.c = torch.as_tensor(centres, dtype=torch.float32)
        self.r = torch.as_tensor(radii, dtype=torch.float32)

    def query(self, points):
        inside = (torch.cdist(points, self.c) <= self.r[None]).any(1).float()
        return inside * 5000.0, inside, torch.stack([inside, 0 * inside, 0 * inside], 1)

    def bounds(self):
        return ROI(tuple((self.c - self.r[:, None]).min(0).values.tolist()), tuple((self.c + self.r[:, None]).max(0).values.tolist()))


def test_analytic_field_through_exporter_and_counter():
    rng = np.random.default_rng(0)
    centres, semi = layout([1, 1, 1, 2, 2, 3, 3], R, 0.0, rng)
    field = SpheresField(centres, semi[:, 0])
    b = field.bounds()
    roi = ROI(tuple(np.array(b.lo) - R), tuple(np.array(b.hi) + R))
    cloud, stats = export_fruit_cloud(field, roi, ExportConfig(progress=False, chunk_points=50_000), fruit_radius=R)
    assert stats.n_kept == len(cloud) > 0
    assert cloud.fill == Fill.solid  # the field's, so the default (auto) counter reads solids
    result = count_fruit(cloud, FruitConfig(radius=R), CountConfig())
    check(result, centres)


def test_export_maps_back_to_world_and_chunks_do_not_matter():
    centres = np.array([[0.1, 0.2, 0.3]])
    sim = Similarity(2.0, np.eye(3), np.array([1.0, -1.0, 0.5]))  # world -> field frame
    field = SpheresField(sim.apply_points(centres), [2 * R])
    roi = ROI(tuple(sim.apply_points(centres)[0] - 3 * R), tuple(sim.apply_points(centres)[0] + 3 * R))
    a, _ = export_fruit_cloud(field, roi, ExportConfig(progress=False, chunk_points=997), R, to_world=sim.inverse())
    b, _ = export_fruit_cloud(field, roi, ExportConfig(progress=False, chunk_points=10**6), R, to_world=sim.inverse())
    np.testing.assert_array_equal(a.points, b.points)
    assert a.voxel_size == pytest.approx(R / 8)
    np.testing.assert_allclose(a.points.mean(0), centres[0], atol=0.2 * R)  # back in the world frame
    assert np.linalg.norm(a.points - centres[0], axis=1).max() <= R + a.voxel_size


class BoxedSpheresField(SpheresField):
    """The same field, telling the exporter where fruit can be: each sphere's bounding box."""

    def support_boxes(self, threshold, min_density):
        return self.c - self.r[:, None], self.c + self.r[:, None]


def test_occupied_bricks_are_the_bricks_with_a_grid_point_in_a_box():
    rng = np.random.default_rng(3)
    roi = ROI((-1.0, -0.7, -0.5), (1.0, 0.7, 0.5))
    voxel = 0.05
    axes = grid_axes(roi, voxel)  # 40 x 28 x 20 points: the last bricks along y and z are cut short
    brick = 6
    lo = torch.from_numpy(rng.uniform(-1.2, 1.0, (12, 3)))
    hi = lo + torch.from_numpy(rng.uniform(0.0, 0.3, (12, 3)))
    hi[0] = lo[0]  # a zero-size box still claims the brick its point lies in
    got = {tuple(b) for b in occupied_bricks(lo, hi, axes, voxel, brick).tolist()}
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)  # (X, Y, Z, 3)
    ijk = np.stack(np.meshgrid(*[np.arange(len(a)) for a in axes], indexing="ij"), -1)

    def bricks_meeting(lo, hi):
        inside = np.zeros(grid.shape[:3], bool)
        for a, b in zip(lo.numpy(), hi.numpy()):
            inside |= np.all((grid >= a) & (grid <= b), -1)
        return {tuple(b) for b in np.unique(ijk[inside] // brick, axis=0).tolist()}

    assert bricks_meeting(lo, hi) <= got <= bricks_meeting(lo - voxel, hi + voxel)
    assert len(got) > 0 and len(occupied_bricks(lo[:0], hi[:0], axes, voxel, brick)) == 0


def test_walking_bricks_keeps_the_same_cloud():
    """Skipping the bricks no support box meets is only a speed-up: the same points in the same order."""
    rng = np.random.default_rng(1)
    centres = rng.uniform(-0.3, 0.3, (5, 3))
    roi = ROI((-0.4,) * 3, (0.4,) * 3)
    cfg = ExportConfig(progress=False, chunk_points=30_000, brick_voxels=8)
    fast, fast_stats = export_fruit_cloud(BoxedSpheresField(centres, [R] * 5), roi, cfg, R)
    full, full_stats = export_fruit_cloud(SpheresField(centres, [R] * 5), roi, cfg, R)
    assert len(full) > 1000 and full_stats.n_walked == -1
    assert 0 < fast_stats.n_walked < full_stats.n_grid / 20
    np.testing.assert_array_equal(fast.points, full.points)
    np.testing.assert_array_equal(fast.fruit_prob, full.fruit_prob)


def test_the_grid_point_limit_counts_the_points_tested_not_the_grid():
    """A grid over the ROI larger than export.max_grid_points exports where the field's bricks hold fewer (a
    small fruit in a wide crown), and a field that cannot box in its fruit is refused with the key named."""
    rng = np.random.default_rng(1)
    centres = rng.uniform(-0.3, 0.3, (5, 3))
    roi = ROI((-0.4,) * 3, (0.4,) * 3)
    cfg = ExportConfig(progress=False, chunk_points=30_000, brick_voxels=8, max_grid_points=100_000)
    cloud, stats = export_fruit_cloud(BoxedSpheresField(centres, [R] * 5), roi, cfg, R)
    assert stats.n_grid > cfg.max_grid_points >= stats.n_walked and len(cloud) > 1000
    with pytest.raises(ConfigError, match=r"export.max_grid_points=1e\+05"):
        export_fruit_cloud(SpheresField(centres, [R] * 5), roi, cfg, R)


def test_thresholds_that_pass_empty_space_walk_the_whole_grid():
    """With both thresholds at 0 every grid point is kept, so support boxes must not skip any."""
    roi = ROI((-0.2,) * 3, (0.2,) * 3)
    cfg = ExportConfig(progress=False, brick_voxels=4, density_mode="raw", density_threshold=0.0, fruit_threshold=0.0)
    cloud, stats = export_fruit_cloud(BoxedSpheresField(np.zeros((1, 3)), [R]), roi, cfg, R)
    assert len(cloud) == stats.n_grid and stats.n_walked == -1


def test_empty_export_warns_with_the_threshold_and_distribution():
    field = SpheresField(np.zeros((1, 3)), [R])
    roi = ROI((-2 * R,) * 3, (2 * R,) * 3)
    with pytest.warns(UserWarning, match=r"density threshold removed nearly everything.*quantiles"):
        cloud, _ = export_fruit_cloud(field, roi, ExportConfig(progress=False, density_mode="raw",
                                                               density_threshold=1e9), R)
    assert len(cloud) == 0
    assert count_fruit(cloud, FruitConfig(radius=R), CountConfig()).count == 0


def test_isolated_fruit():
    centres, semi = layout([1] * 12, R, 0.0, np.random.default_rng(1))
    check(count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R), CountConfig()), centres)


@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
def test_touching_clusters(k):
    centres, semi = layout([k, k, k], R, 0.0, np.random.default_rng(k))
    result = count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R), CountConfig())
    check(result, centres)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_touching_solid_fruit_split_where_their_centroids_are(seed):
    """What a NeRF exports: the visible part of each fruit filled in, sparsely and blurred. Split as shells, a
    sphere fit to a filled group wanders and the centres of touching fruit pull together."""
    rng = np.random.default_rng(seed)
    centres, semi = layout([1, 2, 2, 3, 3, 4], R, 0.1, rng)
    view = np.tile([0.3, -1.0, 0.2], (len(centres), 1))
    cloud = cloud_from_fruit(centres, semi, V, solid=True, view_dirs=view / np.linalg.norm(view[0]), cap_cos=-0.3)
    keep = rng.random(len(cloud)) < 0.5
    sparse = FruitCloud(cloud.points[keep] + rng.normal(0, V, (keep.sum(), 3)), cloud.colors[keep],
                        cloud.fruit_prob[keep], V, cloud.fill)
    check(count_fruit(sparse, FruitConfig(radius=R), CountConfig()), centres, tol_radii=0.5)
    as_shells = count_fruit(sparse, FruitConfig(radius=R, fill=Fill.surface), CountConfig())
    assert match_hungarian(as_shells.centres, centres, gate=0.5 * R).tp < len(centres)


def test_partially_seen_fruit_caps_only():
    rng = np.random.default_rng(2)
    centres, semi = layout([1, 1, 1, 2, 2, 3, 4], R, 0.0, rng)
    view = np.tile([0.3, -1.0, 0.2], (len(centres), 1))
    cloud = cloud_from_fruit(centres, semi, V, view_dirs=view / np.linalg.norm(view[0]), cap_cos=0.0)
    check(count_fruit(cloud, FruitConfig(radius=R), CountConfig()), centres)


def test_size_spread_20_percent_with_outliers():
    rng = np.random.default_rng(3)
    centres, semi = layout([1, 1, 1, 1, 2, 2, 3, 3, 4], R, 0.2, rng)
    cloud = uniform_outliers(cloud_from_fruit(centres, semi, V), 0.10, rng)
    check(count_fruit(cloud, FruitConfig(radius=R), CountConfig()), centres)


def test_fragments_of_one_fruit_merge():
    centres, semi = layout([1, 1, 1, 1], R, 0.0, np.random.default_rng(4))
    cloud = cloud_from_fruit(centres, semi, V)
    # a leaf in front of each fruit: a slab through its middle removes a band of points
    rel = cloud.points - centres[np.argmin(np.linalg.norm(cloud.points[:, None] - centres[None], axis=-1), 1)]
    keep = np.abs(rel[:, 0]) > 0.25 * R
    cut = FruitCloud(cloud.points[keep], cloud.colors[keep], cloud.fruit_prob[keep], V, cloud.fill)
    result = count_fruit(cut, FruitConfig(radius=R), CountConfig())
    check(result, centres)
    assert result.kinds().get("merged", 0) == 4


def test_noise_blobs_are_pruned():
    rng = np.random.default_rng(5)
    centres, semi = layout([1, 1, 2], R, 0.0, rng)
    cloud = cloud_from_fruit(centres, semi, V)
    blobs = [np.array([1.0, 1.0, 1.0]) + rng.normal(0, 0.12 * R, (25, 3)) + i * np.array([0.3, 0, 0]) for i in range(3)]
    noisy = with_points(cloud, np.concatenate(blobs))
    result = count_fruit(noisy, FruitConfig(radius=R), CountConfig())
    check(result, centres)


@pytest.mark.parametrize("given_radius", [True, False])
def test_count_is_scale_invariant(given_radius):
    rng = np.random.default_rng(6)
    centres, semi = layout([1, 1, 1, 1, 1, 1, 2, 2, 3], R, 0.15, rng)
    view = np.tile([0.0, -1.0, 0.0], (len(centres), 1))
    cloud = uniform_outliers(cloud_from_fruit(centres, semi, V, view_dirs=view, cap_cos=-0.2), 0.05, rng)
    counts = []
    for s in (0.1, 1.0, 10.0):
        scaled = cloud.transformed(Similarity(s))
        fruit = FruitConfig(radius=R * s if given_radius else None)
        result = count_fruit(scaled, fruit, CountConfig())
        counts.append(result.count)
        if not given_radius:
            assert result.params.radius_estimated and result.params.radius == pytest.approx(R * s, rel=0.2)
        unscaled = count_fruit(cloud, FruitConfig(radius=result.params.radius / s), CountConfig()).centres
        same = match_hungarian(result.centres / s, unscaled, gate=0.1 * R)
        assert same.tp == len(unscaled) == result.count, "scaled centres must map back onto the unscaled ones"
    assert counts[0] == counts[1] == counts[2] == len(centres)


def test_radius_estimate_from_mostly_single_fruit():
    centres, semi = layout([1] * 10 + [2, 3], R, 0.1, np.random.default_rng(7))
    est = estimate_radius(cloud_from_fruit(centres, semi, V), CountConfig())
    assert est == pytest.approx(R, rel=0.1)


def test_ellipsoid_and_pear_templates():
    rng = np.random.default_rng(8)
    for shape, axes in (("ellipsoid", [0.75, 0.75, 1.0]), ("pear", [0.62, 0.62, 1.0])):
        centres, semi = layout([1, 1, 1, 2], R, 0.0, rng)
        semi = semi * np.asarray(axes)
        cloud = cloud_from_fruit(centres, semi, V, shape=shape)
        check(count_fruit(cloud, FruitConfig(radius=R, shape=shape, axes=axes), CountConfig()), centres)


def test_cloud_ply_round_trip(tmp_path):
    centres, semi = layout([1, 2], R, 0.0, np.random.default_rng(9))
    cloud = cloud_from_fruit(centres, semi, V)
    path = save_cloud(cloud, tmp_path / "fruit_points.ply")
    back = load_cloud(path, V)
    np.testing.assert_allclose(back.points, cloud.points)
    np.testing.assert_allclose(back.fruit_prob, cloud.fruit_prob)
    assert not list(tmp_path.glob(".*"))


def test_estimated_radius_of_elongated_fruit_is_the_long_semi_axis():
    axes = [0.62, 0.62, 1.0]
    centres, semi = layout([1] * 10 + [2], R, 0.05, np.random.default_rng(10))
    cloud = cloud_from_fruit(centres, semi * np.asarray(axes), V, shape="pear")
    result = count_fruit(cloud, FruitConfig(shape="pear", axes=axes), CountConfig())
    assert result.params.radius == pytest.approx(R, rel=0.12)
    check(result, centres)


def test_template_from_ply_scan(tmp_path):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=3.0, resolution=30)  # any scale: normalised to r
    path = tmp_path / "apple_scan.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    centres, semi = layout([1, 1, 2, 3], R, 0.0, np.random.default_rng(11))
    result = count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R, template_ply=str(path)), CountConfig())
    check(result, centres)
    with pytest.raises(ValueError, match="no triangles or points"):
        empty = tmp_path / "empty.ply"
        o3d.io.write_point_cloud(str(empty), o3d.geometry.PointCloud())
        count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R, template_ply=str(empty)), CountConfig())


class LabelledSpheresField(Field):
    """Dense spheres whose fruit probability is set per sphere."""

    def __init__(self, centres, radius, fruit_prob):
        self.c, self.r = torch.as_tensor(centres, dtype=torch.float32), radius
        self.p = torch.as_tensor(fruit_prob, dtype=torch.float32)

    def query(self, points):
        d, which = torch.cdist(points, self.c).min(1)
        inside = (d <= self.r).float()
        return inside * 5000.0, inside * self.p[which], torch.zeros(len(points), 3)


def test_surface_probe_tells_an_empty_field_from_an_unlearned_fruit_and_a_threshold_cut():
    from fruitsplat.export import probe_surfaces, surface_verdict

    centres = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)  # world frame
    sim = Similarity(2.0, np.eye(3), np.array([1.0, -1.0, 0.5]))  # world -> field frame
    field = LabelledSpheresField(sim.apply_points(centres[:3]), 2 * R, [1.0, 0.7, 0.1])  # the 4th fruit is empty
    cfg = ExportConfig(progress=False)
    seen = probe_surfaces(field, centres, np.full(4, R), cfg, R, sim.inverse())
    verdicts = [surface_verdict(float(seen["density"][j]), float(seen["fruit_prob_dense"][j]), cfg) for j in range(4)]
    assert verdicts == ["passes", "below_threshold", "not_learned", "empty"]
    np.testing.assert_allclose(seen["fruit_prob_dense"], [1.0, 0.7, 0.1, 0.0], atol=1e-6)


def nerf_export_clusters() -> tuple[FruitCloud, np.ndarray]:
    """43 clusters of a NeRF's export of the default apple scene (seed 0, radius 1, voxel r/8) and their 86 fruit
    centres: 19 clusters that a half-voxel margin alone splits into more fruit than they hold, 8 that hold 2-5
    fruit and 16 single fruit. Stored as the steps between sorted grid indices (tests/data, 38 kB)."""
    data = np.load(Path(__file__).parent / "data" / "nerf_apple_clusters.npz")
    voxel = float(data["voxel_radii"])
    grid = np.stack(np.unravel_index(np.cumsum(data["index_steps"]), data["span"]), 1)
    points = grid * voxel
    cloud = FruitCloud(points, np.ones((len(points), 3), np.float32), np.ones(len(points), np.float32), voxel,
                       Fill.solid)
    return cloud, data["truth"] * voxel


def test_blur_of_a_solid_export_is_not_split_into_more_fruit():
    """A NeRF's solid leaves a blurred boundary that more templates always shave a little; a split that only does
    that counts one fruit twice. The extra fruit must beat one fruit's own score, and true splits still do."""
    cloud, truth = nerf_export_clusters()
    fruit = FruitConfig(radius=1.0)
    tie_only = count_fruit(cloud, fruit, CountConfig(split_gain_solid=0.0))
    default = count_fruit(cloud, fruit, CountConfig())
    assert 0.1 < default.params.single_score < 0.5  # a blurred solid: neither an exact fit nor a miss
    assert tie_only.params.single_score == 0.0  # not computed where it is not used
    found = [match_hungarian(r.centres, truth, gate=2.0) for r in (tie_only, default)]
    assert found[0].tp == found[1].tp == len(truth)  # every fruit found either way: the real splits survive
    assert default.count < tie_only.count - 3  # and fewer fruit counted twice


def test_splits_in_worker_processes_count_the_same_as_in_one():
    """The splits are farmed out to processes (count.workers=2 asks for them whatever the amount of work); the
    count must not depend on it."""
    cloud, _ = nerf_export_clusters()
    fruit = FruitConfig(radius=1.0)
    one, two = (count_fruit(cloud, fruit, CountConfig(workers=w)) for w in (1, 2))
    assert sum(c.kind == "multi" for c in one.clusters) >= 16  # many splits, in an order the pool could change
    assert [(c.kind, c.k) for c in one.clusters] == [(c.kind, c.k) for c in two.clusters]
    np.testing.assert_array_equal(one.centres, two.centres)


def test_a_small_count_starts_no_worker_processes(monkeypatch):
    """With count.workers=0 the pool is started only for splits worth more than its start-up (~1 s): a tree of a
    few dozen touching fruit is split in the calling process."""
    import fruitsplat.count.split as split

    def no_pool(*args, **kwargs):
        raise AssertionError("a worker pool was started for a small count")

    monkeypatch.setattr(split, "ProcessPoolExecutor", no_pool)
    centres, semi = layout([2, 3, 2, 3], R, 0.0, np.random.default_rng(4))
    result = count_fruit(cloud_from_fruit(centres, semi, V), FruitConfig(radius=R), CountConfig(workers=0))
    assert sum(c.kind == "multi" for c in result.clusters) >= 2  # there were splits to farm out
    check(result, centres)
