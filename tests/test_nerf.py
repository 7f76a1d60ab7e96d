import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fruitsplat.backends import Field, fit, kernels
from fruitsplat.backends.nerf import NerfBackend, NerfConfig, NerfField
from fruitsplat.backends.nerf.config import planned_rays
from fruitsplat.backends.nerf.grid import DenseGrid
from fruitsplat.capture import Cameras
from recorders import ListRecorder, interrupted_and_resumed
from scenes import small_capture

TINY = NerfConfig(density_res=32, color_res=24, fruit_res=16, samples_per_ray=32, rays_per_step=256, steps=100,
                  occupancy_warmup=60, occupancy_every=10, eval_every=0, chunk_rays=1024)


@pytest.fixture(scope="module")
def capture():
    return small_capture(n_views=6, width=32, height=24)


@pytest.fixture(scope="module")
def trained(capture):
    backend = NerfBackend(TINY)
    rec = ListRecorder()
    fit(backend, capture, recorder=rec, progress=False)
    return backend, rec


def test_loss_decreases(trained, capture):
    backend, rec = trained
    loss = rec.values["train/loss"]
    assert np.mean(loss[-20:]) < np.mean(loss[:10])
    # the full-image error on the training views, free of batch noise, falls clearly
    untrained = NerfBackend(dataclasses.replace(TINY, steps=1))
    fit(untrained, capture, progress=False)
    assert backend.evaluate(capture)["psnr"] > untrained.evaluate(capture)["psnr"] + 2.0


def test_larger_views_get_more_steps_and_rays_until_each_pixel_is_drawn_ray_passes_times():
    """The default's 2,048 rays x 1,200 steps draw 90 views of 256² 0.42 times each, so it runs as configured; at 512²
    they would draw each pixel a quarter as often, and steps and rays each grow by the square root of that."""
    cfg = NerfConfig()
    views = {size: Cameras(np.tile(np.eye(4), (90, 1, 1)), size, size, size / 2, size / 2, size, size)
             for size in (256, 512, 1024)}
    assert planned_rays(cfg, views[256]) == cfg
    for size in (512, 1024):
        plan = planned_rays(cfg, views[size])
        assert plan.steps * plan.rays_per_step >= cfg.ray_passes * 90 * size * size
        assert plan.steps / cfg.steps == pytest.approx(plan.rays_per_step / cfg.rays_per_step, rel=1e-3)
        assert plan.steps * plan.rays_per_step < 1.01 * cfg.ray_passes * 90 * size * size
    assert planned_rays(dataclasses.replace(cfg, ray_passes=0.0), views[1024]) == dataclasses.replace(cfg, ray_passes=0.0)
    assert planned_rays(dataclasses.replace(cfg, steps=0), views[1024]).steps == 0


def test_a_fit_runs_the_planned_steps_and_rays(capture):
    pixels = len(capture.cameras) * capture.cameras.width * capture.cameras.height
    cfg = dataclasses.replace(TINY, steps=4, rays_per_step=64, ray_passes=3.5 * 4 * 64 / pixels)  # 3.5x short
    backend = NerfBackend(cfg)
    rec = ListRecorder()
    fit(backend, capture, recorder=rec, progress=False)
    assert (backend.step, backend.cfg.steps, backend.cfg.rays_per_step) == (8, 8, 120)  # both x sqrt(3.5), rounded up
    assert len(rec.values["train/loss"]) == 8


def test_semantic_loss_never_reaches_density_or_colour():
    torch.manual_seed(0)
    field = NerfField(TINY, torch.full((3,), -1.0), torch.full((3,), 1.0))
    with torch.no_grad():
        field.density.table.normal_(0, 3)  # some geometry, so weights are not all zero
    o = torch.randn(128, 3)
    o = o / o.norm(dim=1, keepdim=True) * 3
    out = field.render(o, -o / o.norm(dim=1, keepdim=True), None, randomise=True)
    target = (torch.rand(128) > 0.5).float()
    F.binary_cross_entropy_with_logits(out["fruit_logit"], target).backward()
    for name, p in field.named_parameters():
        if not name.startswith("fruit"):
            assert p.grad is None or torch.count_nonzero(p.grad) == 0, name
    assert torch.count_nonzero(field.fruit.table.grad) > 0
    assert torch.count_nonzero(field.fruit_mlp[0].weight.grad) > 0


def test_query_is_chunk_invariant(trained):
    backend, _ = trained
    pts = torch.rand(5000, 3) * 2 - 1
    whole = backend.nerf.query(pts)
    backend.nerf.cfg = dataclasses.replace(backend.nerf.cfg, chunk_points=777)
    try:
        chunked = backend.nerf.query(pts)
    finally:
        backend.nerf.cfg = dataclasses.replace(backend.nerf.cfg, chunk_points=TINY.chunk_points)
    for a, b in zip(whole, chunked):  # equal up to float rounding of differently sized matmuls
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_save_load_reproduces_renders(trained, capture, tmp_path):
    backend, _ = trained
    path = backend.save(tmp_path / "nerf.pt")
    again = NerfBackend().load(path)
    a, b = backend.render(capture.cameras, 1), again.render(capture.cameras, 1)
    for key in ("rgb", "fruit", "depth", "alpha"):
        np.testing.assert_array_equal(a[key], b[key])


def test_fixed_seed_reproduces_a_short_run(capture):
    cfg = dataclasses.replace(TINY, steps=15)
    a, b = NerfBackend(cfg), NerfBackend(cfg)
    fit(a, capture, progress=False)
    fit(b, capture, progress=False)
    for (name, pa), (_, pb) in zip(a.nerf.state_dict().items(), b.nerf.state_dict().items()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=name)


def test_an_interrupted_and_resumed_fit_equals_an_uninterrupted_one(capture, tmp_path):
    """Ctrl-C at step 37 leaves a checkpoint; resuming from it gives the very parameters, optimizer moments and
    occupancy of a fit never interrupted (the ray batches and sample jitter continue where they stopped). The
    capture has no SfM points, so the density starts as fog and condenses at step 48, after the interruption."""
    cfg = dataclasses.replace(TINY, steps=80, occupancy_warmup=30, occupancy_every=10, fog_condense_at=0.6)
    whole, resumed, rec = interrupted_and_resumed(lambda: NerfBackend(cfg), capture, 37, tmp_path / "partial.pt")
    assert len(rec.values["train/loss"]) == 80 - 38 and resumed.step == 80
    a, b = whole.state_dict(training=True), resumed.state_dict(training=True)
    for name in a["field"]:
        torch.testing.assert_close(a["field"][name], b["field"][name], rtol=0, atol=0, msg=name)
    assert torch.equal(a["occupancy"], b["occupancy"])
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        torch.testing.assert_close(sa["exp_avg_sq"], sb["exp_avg_sq"], rtol=0, atol=0)


@pytest.mark.parametrize("case", ["no_masks", "no_fruit"])
def test_bad_masks_train_rgb_and_warn(capture, case):
    cap = dataclasses.replace(capture, masks=None if case == "no_masks" else np.zeros_like(capture.masks))
    backend = NerfBackend(dataclasses.replace(TINY, steps=20))
    with pytest.warns(UserWarning, match="no fruit masks" if case == "no_masks" else "no fruit pixels"):
        report = fit(backend, cap, progress=False)
    assert np.isfinite(report.final_loss)
    r = backend.render(cap.cameras, 0)
    assert np.isfinite(r["rgb"]).all() and np.isfinite(r["fruit"]).all()


def test_sfm_points_seed_a_solid_start_only_where_they_are():
    cfg = NerfConfig(density_res=16, color_res=8, fruit_res=8, samples_per_ray=32, init_alpha=1e-3)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    step = float(torch.tensor([2.0, 2, 2]).norm()) / cfg.samples_per_ray
    point = torch.tensor([[0.2, -0.3, 0.5]])
    far = torch.tensor([[-0.8, 0.8, -0.8]])
    before = field.sigma(field.normalise(far))
    seeded = field.seed_density(point, alpha=0.5, dilate=1)
    assert seeded == 27  # the nearest vertex and its 26 neighbours
    alpha_at = lambda p: float(1 - torch.exp(-field.sigma(field.normalise(p)).detach() * step))  # noqa: E731
    assert alpha_at(point) == pytest.approx(0.5, rel=1e-4)
    assert torch.equal(field.sigma(field.normalise(far)), before)


def test_a_fog_start_says_how_few_sfm_points_lie_on_the_tree(capture):
    """Too few SfM points in the ROI start the density as fog, which makes every step dearer: the user is told how
    many there were. Enough points, or seeding turned off on purpose, say nothing."""
    ground = np.array([[0.3, -0.2, -0.4], [-0.5, 0.4, -0.4], [0.1, 0.6, -0.4]])  # under the ROI (z 0..1.5)
    tree = np.array([[0.0, 0.0, 0.75]])
    cap = dataclasses.replace(capture, points=np.concatenate([ground, tree]))

    def start(cfg):
        backend = NerfBackend(cfg)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            backend.build(cap, torch.Generator().manual_seed(0))
        return backend.cfg.init_alpha, [str(w.message) for w in seen]

    alpha, said = start(dataclasses.replace(TINY, sfm_init_min_points=2))
    assert alpha == TINY.init_alpha_unseeded
    assert len(said) == 1 and "1 of the capture's 4 SfM points lie in the ROI" in said[0]
    assert "sfm_init_min_points=2" in said[0]
    alpha, said = start(dataclasses.replace(TINY, sfm_init_min_points=1))
    assert alpha == TINY.init_alpha and not said
    alpha, said = start(dataclasses.replace(TINY, sfm_init_alpha=0.0))
    assert alpha == TINY.init_alpha_unseeded and not said


def test_condensing_the_fog_empties_what_is_still_fog_and_keeps_what_grew():
    """Vertices under the kept alpha (a sample step's) go to the empty alpha; denser ones keep their value."""
    cfg = dataclasses.replace(TINY, init_alpha=1e-2)  # a fog start: raw 0 is the fog's alpha
    field = NerfField(cfg, torch.full((3,), -1.0), torch.full((3,), 1.0))
    table = field.density.table.view(32, 32, 32)
    with torch.no_grad():
        table[:4] = 3.0  # grown out of the fog
        table[4:8] = -1.0  # thinned below it
    before = field.density.table.detach().clone()

    def alpha() -> torch.Tensor:
        return -torch.expm1(-field.sigma_of_raw(field.density.table[:, 0]) * field.sample_step)

    assert float(alpha().view(32, 32, 32)[10:].mean()) == pytest.approx(1e-2, rel=1e-3)
    assert field.condense_fog(2e-2, 1e-4) == 4 * 32 * 32
    after = alpha().detach().view(32, 32, 32)
    assert torch.equal(field.density.table.view(32, 32, 32)[:4], before.view(32, 32, 32)[:4])
    torch.testing.assert_close(after[4:], torch.full_like(after[4:], 1e-4), rtol=1e-3, atol=0)


def test_a_fog_start_condenses_once_at_fog_condense_at_and_a_seeded_start_never(capture, monkeypatch):
    """The fog is condensed at step fog_condense_at × steps, to the seeded start's near-empty alpha, once; a start
    from SfM points is never condensed."""
    calls = []
    original = NerfField.condense_fog

    def spy(self, keep_alpha, empty_alpha):
        calls.append((backend.step, keep_alpha, empty_alpha))
        return original(self, keep_alpha, empty_alpha)

    monkeypatch.setattr(NerfField, "condense_fog", spy)
    cfg = dataclasses.replace(TINY, steps=40, fog_condense_at=0.5)
    backend = NerfBackend(cfg)
    fit(backend, capture, progress=False)  # no SfM points: fog
    assert calls == [(20, 2 * TINY.init_alpha_unseeded, TINY.init_alpha)]
    calls.clear()
    tree = np.random.default_rng(0).uniform(capture.roi.lo, capture.roi.hi, (50, 3))
    backend = NerfBackend(dataclasses.replace(cfg, sfm_init_min_points=10))
    fit(backend, dataclasses.replace(capture, points=tree), progress=False)
    assert backend.cfg.init_alpha == TINY.init_alpha and calls == []


def test_fruit_view_vertices_start_solid_with_their_neighbours_within_mask_init_dilate(capture):
    """The vote passes vertices inside a fruit; mask_init_dilate grows the solid start out to the fruit's surface,
    keeping every vertex the vote passed, and with mask_init_grow_below only its parts smaller than a fruit."""
    def seeded(dilate, grow_below=0.0):
        backend = NerfBackend(dataclasses.replace(TINY, sfm_init_alpha=0.5, mask_init_dilate=dilate,
                                                  mask_init_grow_below=grow_below))
        backend.build(capture, torch.Generator().manual_seed(0))
        table = backend.nerf.density.table[:, 0]
        return table == table.max()  # the solid start: every other vertex starts at the far lower init_alpha

    inside, grown, grown_small = seeded(0), seeded(1), seeded(1, grow_below=1.0)
    assert 0 < int(inside.sum()) < int(grown.sum()) and bool(grown[inside].all())
    assert int(inside.sum()) <= int(grown_small.sum()) <= int(grown.sum())
    assert bool(grown_small[inside].all()) and bool(grown[grown_small].all())


def test_only_parts_smaller_than_grow_below_are_grown():
    """A lone vertex (a fruit the vote saw in part) grows by `dilate`; a block of 27 vertices (a whole fruit)
    starts as it is, so a well-seen fruit does not start a cell too fat."""
    cfg = NerfConfig(density_res=32, color_res=8, fruit_res=8, init_alpha=1e-6)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    spacing = 2 / (cfg.density_res - 1)
    lone = torch.tensor([[-0.5, -0.5, -0.5]])
    offsets = torch.stack(torch.meshgrid(*[torch.tensor([-1.0, 0, 1])] * 3, indexing="ij"), -1).reshape(-1, 3)
    block = torch.tensor([0.4, 0.4, 0.4]) + offsets * spacing
    assert field.seed_density(torch.cat([lone, block]), alpha=0.5, dilate=1, grow_below=10) == 27 + 27
    solid = field.density.table[:, 0] == field.density.table[:, 0].max()
    assert int(solid.sum()) == 54
    fresh = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    assert fresh.seed_density(torch.cat([lone, block]), alpha=0.5, dilate=1) == 27 + 125


def test_fruit_support_keeps_exactly_the_dense_points():
    """Without a fruit threshold the exporter queries exactly the points in fruit_support, so it must hold wherever
    the density reaches the exporter's min_density, low or high, and drop every other point."""
    cfg = NerfConfig(density_res=32, color_res=8, fruit_res=8, occupancy_res=16, init_alpha=1e-6,
                     occupancy_threshold=1e-2)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    field.seed_density(torch.tensor([[0.2, -0.3, 0.5], [-0.6, 0.1, 0.0]]), alpha=0.5, dilate=1)
    points = torch.rand(50_000, 3, generator=torch.Generator().manual_seed(0)) * 2.2 - 1.1
    with torch.no_grad():
        sigma = field.sigma(field.normalise(points))
    inside = field.inside(points)
    occupied_density = -math.log1p(-cfg.occupancy_threshold) / field.cell
    for min_density in (0.5 * occupied_density, 2 * occupied_density, float(sigma[inside].max()) / 3):
        dense = inside & (sigma >= min_density)
        assert dense.sum() > 30
        assert torch.equal(field.fruit_support(points, 0.0, min_density), dense)
    # a later edit of the density is seen (the cached cells are rebuilt)
    with torch.no_grad():
        field.density.table.fill_(20.0)
    assert torch.equal(field.fruit_support(points, 0.0, 2 * occupied_density), inside)


def test_outer_shell_models_what_lies_beyond_the_box():
    """Rays that miss the box are shaded by the contracted outer grids: an opaque outer shell of one colour
    is what they render, and a ray through the box sees the box's matter in front of the shell."""
    cfg = dataclasses.replace(TINY, outer_res=16, outer_samples=16, init_alpha=1e-4)
    field = NerfField(cfg, torch.full((3,), -1.0), torch.full((3,), 1.0))
    contracted = field.contract(torch.tensor([[0.5, 0.0, 0.0], [3.0, 0.0, 0.0], [1e6, 0.0, 0.0]]))
    assert torch.allclose(contracted[:, 0], torch.tensor([0.5, 2 - 1 / 3, 2.0]), atol=1e-5)
    with torch.no_grad():
        field.outer_density.table.fill_(10.0)
        field.outer_rgb.table[:, 0] = 5.0  # red outside
        field.outer_rgb.table[:, 1:] = -5.0
        field.density.table.fill_(-30.0)
        field.density.table.view(16 * 2, 16 * 2, 16 * 2)[12:20, 12:20, 12:20] = 30.0  # a solid core
        field.base_rgb.table.fill_(-5.0)  # black inside
    origins = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.0, -5.0]])
    dirs = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # misses the box; goes through its core
    out = field.render(origins, dirs, None, randomise=False)
    assert out["rgb"][0, 0] > 0.9 and out["rgb"][0, 1:].max() < 0.1 and out["alpha"][0] < 1e-3
    assert out["rgb"][1].max() < 0.05 and out["alpha"][1] > 0.99
    assert out["fruit_prob"][0] < 1e-3


def test_depth_is_where_a_ray_meets_half_its_opacity_not_pulled_forward_by_fog():
    """A fog that takes 40 % of a ray's opacity in front of a solid core: the rendered depth is the core's front
    face (the weighted mean would lie ~0.2 in front of it, three cells), and a ray that meets nothing reads 0."""
    cfg = dataclasses.replace(TINY, outer_res=0, samples_per_ray=256, min_transmittance=0)
    field = NerfField(cfg, torch.full((3,), -1.0), torch.full((3,), 1.0))
    fog = -math.log(0.6) / 0.77  # the ray crosses 0.77 of fog before the core
    with torch.no_grad():
        field.density.table.fill_(math.log(math.expm1(fog * field.cell)) - field.density_shift)
        field.density.table.view(32, 32, 32)[12:20, 12:20, 12:20] = 30.0  # a solid core from z = -0.226
    out = field.render(torch.tensor([[0.0, 0.0, -5.0]]), torch.tensor([[0.0, 0.0, 1.0]]), None, randomise=False)
    front = 5.0 - 1 + 12 * 2 / 31
    assert out["alpha"][0] > 0.99 and abs(float(out["depth"][0]) - front) < 2 / 31
    with torch.no_grad():
        field.density.table.fill_(-60.0)
    assert float(field.render(torch.tensor([[0.0, 0.0, -5.0]]), torch.tensor([[0.0, 0.0, 1.0]]), None,
                              randomise=False)["depth"][0]) == 0.0


def test_export_with_the_support_test_keeps_the_same_cloud():
    """Skipping the points fruit_support rejects (and the bricks support_boxes miss) is only a speed-up: the cloud
    equals a full query's, and only the bricks around the dense blobs are walked."""
    from fruitsplat.capture import ROI
    from fruitsplat.export import ExportConfig, export_fruit_cloud

    cfg = NerfConfig(density_res=32, color_res=8, fruit_res=8, occupancy_res=16, init_alpha=1e-6)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    field.seed_density(torch.tensor([[0.2, -0.3, 0.5], [-0.6, 0.1, 0.0]]), alpha=0.9, dilate=2)

    class QueryOnly(Field):  # the same field without the support test
        def query(self, points):
            return field.query(points)

    roi = ROI((-0.9, -0.9, -0.9), (0.9, 0.9, 0.9))
    export = ExportConfig(voxel_size=0.02, fruit_threshold=0.0, progress=False, chunk_points=20_000, brick_voxels=16)
    fast, fast_stats = export_fruit_cloud(field, roi, export, fruit_radius=0.1)
    full, full_stats = export_fruit_cloud(QueryOnly(), roi, export, fruit_radius=0.1)
    assert len(full) > 100
    assert 0 < fast_stats.n_evaluated < full_stats.n_grid / 10
    # only the bricks of the density cells that may reach the threshold were walked: the two blobs' (the coarser,
    # dilated occupancy grid would walk 199,168 of the 729,000 grid points)
    assert 0 < fast_stats.n_walked <= 100_000
    np.testing.assert_array_equal(fast.points, full.points)
    np.testing.assert_array_equal(fast.fruit_prob, full.fruit_prob)


def test_support_test_keeps_points_whose_float32_alpha_rounds_to_one():
    """With export.density_threshold=1 the exporter keeps points whose float32 1 - exp(-σ·r) rounds to 1;
    the support test must keep them too."""
    from fruitsplat.capture import ROI
    from fruitsplat.export import ExportConfig, export_fruit_cloud

    cfg = NerfConfig(density_res=32, color_res=8, fruit_res=8, occupancy_res=16, init_alpha=1e-6)
    field = NerfField(cfg, torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1]))
    with torch.no_grad():
        field.density.table.view(32, 32, 32)[10:20, 10:20, 10:20] = 30.0  # σ·r ≈ 27: float32 alpha is 1

    class QueryOnly(Field):
        def query(self, points):
            return field.query(points)

    roi = ROI((-0.9, -0.9, -0.9), (0.9, 0.9, 0.9))
    export = ExportConfig(voxel_size=0.05, density_threshold=1.0, fruit_threshold=0.0, progress=False)
    fast, _ = export_fruit_cloud(field, roi, export, fruit_radius=0.1)
    full, _ = export_fruit_cloud(QueryOnly(), roi, export, fruit_radius=0.1)
    assert len(full) > 100
    np.testing.assert_array_equal(fast.points, full.points)


@pytest.mark.skipif(kernels.compiler() is None, reason="no C compiler")
@pytest.mark.parametrize("res,channels", [(7, 1), (16, 4)])
def test_compiled_grid_lookup_matches_the_gather(res, channels):
    """Values and table gradients of the compiled lookup equal the index_select path's, with points outside the
    grid (clamped to its faces), on its corners and on the last cell's far face."""
    gen = torch.Generator().manual_seed(res)
    reference, compiled = DenseGrid(res, channels, kernel="torch"), DenseGrid(res, channels, kernel="c")
    with torch.no_grad():
        reference.table.normal_(generator=gen)
        compiled.table.copy_(reference.table)
    points = torch.rand(5000, 3, generator=gen) * 2.4 - 1.2
    points[:3] = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, 0.999]])
    weights = torch.rand(5000, channels, generator=gen)
    results = []
    for grid in (reference, compiled):
        out = grid(points)
        (out * weights).sum().backward()
        results.append((out.detach(), grid.table.grad))
    assert float(results[0][1].abs().max()) > 0
    torch.testing.assert_close(results[1][0], results[0][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(results[1][1], results[0][1], atol=1e-4, rtol=1e-5)
