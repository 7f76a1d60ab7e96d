"""The splatting backend: densification bookkeeping, the field view, checkpoints, the 3DGS PLY, a short fit."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from fruitsplat.backends import fit
from fruitsplat.backends.base import ScheduleStage, planned_steps
from fruitsplat.backends.splat import SplatBackend, SplatConfig, SplatField
from fruitsplat.backends.splat.config import DensifyConfig, InitConfig, LearningRates
from fruitsplat.backends.splat.field import FieldSettings
from fruitsplat.backends.splat.gaussians import PARAMS, SPLIT_SHRINK, Densifier, Gaussians
from fruitsplat.backends.splat.rasterize import covariances
from fruitsplat.backends.splat.trainer import planned_cap
from fruitsplat.capture import ROI, Cameras
from recorders import ListRecorder, interrupted_and_resumed
from scenes import small_capture

TINY = SplatConfig(steps=120, init=InitConfig(n_box=400, n_background=100, colour_views=3),
                   densify=DensifyConfig(start=40, every=40, max_gaussians=3000, reset_every=0),
                   schedule=[ScheduleStage(0.0, 2, 0), ScheduleStage(0.5, 1, 0)], eval_every=0, checkpoint_every=0)


def random_gaussians(n, seed=0, sh_rest=3):
    g = torch.Generator().manual_seed(seed)
    return Gaussians({
        "means": torch.randn(n, 3, generator=g) * 0.5,
        "quats": torch.randn(n, 4, generator=g),
        "log_scales": torch.randn(n, 3, generator=g) * 0.3 - 2.5,
        "opacity_logits": torch.randn(n, generator=g),
        "sh0": torch.randn(n, 1, 3, generator=g),
        "sh_rest": torch.randn(n, sh_rest, 3, generator=g),
        "fruit_logits": torch.randn(n, generator=g),
    })


@pytest.fixture(scope="module")
def capture():
    return small_capture(n_views=8, width=48, height=36)


@pytest.fixture(scope="module")
def trained(capture):
    backend = SplatBackend(TINY)
    rec = ListRecorder()
    fit(backend, capture, recorder=rec, progress=False)
    return backend, rec


# --- densification -------------------------------------------------------------------------------
def test_densify_keeps_parameters_and_adam_state_aligned():
    g = random_gaussians(50)
    g.make_optimizers(LearningRates(), 1.0)
    sum(p.square().sum() for p in g.params.values()).backward()
    g.step()  # Adam moments now hold per-Gaussian values
    before = {k: v.detach().clone() for k, v in g.params.items()}
    moments = {k: g.optimizers[k].state[g.params[k]]["exp_avg"].clone() for k in PARAMS}
    cfg = DensifyConfig(start=0, every=1, grad_threshold=0.5, small_scale=0.1, prune_opacity=0.3, max_gaussians=1000,
                        reset_every=0)
    d = Densifier(cfg, scene_scale=1.0, total_steps=10)
    grads = torch.zeros(50, 2)
    grads[:20] = 1.0  # the first 20 have high gradients: 20 grow
    d.accumulate(g, torch.arange(50), grads, width=2, height=2)
    small = g.scales.max(1).values <= 0.1
    faint = g.opacities < 0.3
    out = d.refine(g, step=1, generator=torch.Generator().manual_seed(0))
    n_clone, n_split = int(small[:20].sum()), int((~small[:20]).sum())
    assert out["cloned"] == n_clone and out["split"] == n_split
    for k in PARAMS:
        assert g.params[k].shape[0] == len(g), k
        state = g.optimizers[k].state[g.params[k]]
        assert state["exp_avg"].shape == g.params[k].shape and state["exp_avg_sq"].shape == g.params[k].shape, k
        assert g.optimizers[k].param_groups[0]["params"][0] is g.params[k], k
    # the Gaussians that were neither split nor pruned keep their values and Adam moments, in order, at the front
    split = (torch.arange(50) < 20) & ~small
    untouched = torch.nonzero(~split & ~faint).squeeze(1)
    for k in PARAMS:
        torch.testing.assert_close(g.params[k].detach()[: len(untouched)], before[k][untouched])
        torch.testing.assert_close(g.optimizers[k].state[g.params[k]]["exp_avg"][: len(untouched)], moments[k][untouched])
    # every fruit logit now present descends from an original Gaussian's (clones and split children copy it)
    assert set(np.round(g.params["fruit_logits"].detach().numpy(), 6)) <= set(np.round(before["fruit_logits"].numpy(), 6))


def test_densify_respects_the_cap():
    g = random_gaussians(30)
    g.make_optimizers(LearningRates(), 1.0)
    d = Densifier(DensifyConfig(start=0, every=1, grad_threshold=0.0, prune_opacity=0.0, max_gaussians=35,
                                reset_every=0), 1.0, 10)
    d.accumulate(g, torch.arange(30), torch.ones(30, 2), 2, 2)
    d.refine(g, 1, torch.Generator().manual_seed(0))
    assert len(g) <= 35


def test_densify_grows_gaussians_the_fruit_masks_pull_both_ways():
    """The fruit channel trains on detached geometry, so a Gaussian across a fruit's edge shows no screen-space
    gradient; its fruit logit is pulled up by the views that see fruit through it and down by the others."""
    g = random_gaussians(8)
    g.make_optimizers(LearningRates(), 1.0)
    logits = g.params["fruit_logits"].detach().clone()
    d = Densifier(DensifyConfig(start=0, every=1, prune_opacity=0.0, max_gaussians=100, reset_every=0), 1.0, 10)
    ids, no_screen_grad = torch.arange(8), torch.zeros(8, 2)
    for sign in (1.0, -1.0, 1.0, -1.0):
        fruit_grad = torch.tensor([sign, 1.0, 1.0, 1.0, sign * 1e-3, 0.1, 0.1, 0.1])
        d.accumulate(g, ids, no_screen_grad, 2, 2, fruit_grad)
    assert d.contested().tolist() == [True] + [False] * 7  # 1-3 agree; 4 is pulled both ways, but weakly
    d.refine(g, 1, torch.Generator().manual_seed(0))
    assert len(g) == 9
    # clone or split, the contested Gaussian now has two descendants carrying its fruit logit; the rest one each
    grown = g.params["fruit_logits"].detach()
    assert [int(torch.isclose(grown, logits[j]).sum()) for j in range(8)] == [2] + [1] * 7
    off = Densifier(DensifyConfig(start=0, every=1, prune_opacity=0.0, max_gaussians=100, reset_every=0,
                                  fruit_room=0.0), 1.0, 10)
    off.accumulate(g, torch.arange(len(g)), torch.zeros(len(g), 2), 2, 2, torch.ones(len(g)))
    assert not off.contested().any()


def test_an_opacity_reset_lowers_every_opacity_and_from_then_on_the_huge_gaussians_are_pruned():
    """splat_big keeps 3DGS's periodic reset: at a multiple of reset_every every opacity drops to at most
    reset_opacity, and only after the first reset are Gaussians wider than prune_scale × the scene scale pruned."""
    g = random_gaussians(8)
    g.params["log_scales"].data[:] = math.log(0.02)
    g.params["log_scales"].data[0] = math.log(0.5)  # half the scene scale
    g.params["opacity_logits"].data[:] = 2.0
    g.make_optimizers(LearningRates(), 1.0)
    d = Densifier(DensifyConfig(start=0, every=1, prune_opacity=0.0, max_gaussians=8, reset_every=2,
                                reset_opacity=0.01, prune_scale=0.1), 1.0, 10)
    generator = torch.Generator().manual_seed(0)

    def refine(step):
        d.accumulate(g, torch.arange(len(g)), torch.zeros(len(g), 2), 2, 2)
        return d.refine(g, step, generator)

    assert refine(1)["pruned"] == 0 and len(g) == 8 and d.resets == 0
    assert bool((g.opacities > 0.5).all())
    assert refine(2)["pruned"] == 0 and len(g) == 8 and d.resets == 1
    assert float(g.opacities.detach().max()) <= 0.01 + 1e-6
    assert refine(3)["pruned"] == 1 and len(g) == 7
    assert float(g.scales.detach().max()) < 0.1


def test_contested_gaussians_grow_past_the_cap_and_the_screen_space_growth_does_not():
    """On a dense tree the cap binds early; the fruit edges the masks disagree on may still grow, up to
    fruit_overflow of the cap more, while a Gaussian with a high screen-space gradient waits for room."""
    def at_the_cap(overflow: float) -> int:
        g = random_gaussians(8)
        g.make_optimizers(LearningRates(), 1.0)
        d = Densifier(DensifyConfig(start=0, every=1, prune_opacity=0.0, max_gaussians=8, reset_every=0,
                                    fruit_overflow=overflow), 1.0, 10)
        screen_grad = torch.zeros(8, 2)
        screen_grad[1] = 1.0  # far above grad_threshold
        for sign in (1.0, -1.0, 1.0, -1.0):
            d.accumulate(g, torch.arange(8), screen_grad, 2, 2,
                         torch.tensor([sign, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1]))
        assert d.contested().tolist() == [True] + [False] * 7
        d.refine(g, 1, torch.Generator().manual_seed(0))
        return len(g)

    assert at_the_cap(0.5) == 9  # the contested one grew; the screen-space one did not
    assert at_the_cap(0.0) == 8


def test_the_growth_past_the_cap_is_the_fruit_edges_backlog_when_it_first_bound():
    """A tree with few fruit has few edges waiting when the cap binds, so it must not go on growing to the
    hard cap as new contested Gaussians appear; the backlog survives a checkpoint."""
    g = random_gaussians(8)
    g.make_optimizers(LearningRates(), 1.0)
    cfg = DensifyConfig(start=0, every=1, prune_opacity=0.0, max_gaussians=8, reset_every=0, fruit_overflow=0.5,
                        overflow_per_edge=3.0)
    d = Densifier(cfg, 1.0, 10)

    def pull_both_ways(densifier: Densifier, n_contested: int) -> None:
        for sign in (1.0, -1.0, 1.0, -1.0):  # the first n_contested are pulled both ways, with large gradients
            fruit_grad = torch.full((len(g),), 0.1)
            fruit_grad[:n_contested] = sign
            densifier.accumulate(g, torch.arange(len(g)), torch.zeros(len(g), 2), 2, 2, fruit_grad)

    pull_both_ways(d, 1)
    d.refine(g, 1, torch.Generator().manual_seed(0))
    assert (d.backlog, len(g)) == (1, 9)  # one edge waited when the cap bound: it grew, past the cap
    resumed = Densifier(cfg, 1.0, 10)
    resumed.load_state_dict(d.state_dict())
    pull_both_ways(resumed, 4)
    assert int(resumed.contested().sum()) == 4
    resumed.refine(g, 2, torch.Generator().manual_seed(0))
    assert len(g) == 11  # four edges wait, but the growth past the cap ends at 3 per edge of the backlog (1)


def test_a_contested_gaussian_is_split_even_where_it_is_small_enough_to_clone():
    """A clone sits where its original does and gets the same fruit gradient, so the pair could never tell
    the fruit side of an edge from the other; the two halves of a split can."""
    g = random_gaussians(8)
    g.make_optimizers(LearningRates(), 1.0)
    before = {k: v.detach().clone() for k, v in g.params.items()}
    d = Densifier(DensifyConfig(start=0, every=1, prune_opacity=0.0, small_scale=10.0, max_gaussians=100,
                                reset_every=0), 1.0, 10)  # every Gaussian is small: screen-space growth would clone
    for sign in (1.0, -1.0, 1.0, -1.0):
        d.accumulate(g, torch.arange(8), torch.zeros(8, 2), 2, 2,
                     torch.tensor([sign, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1]))
    d.refine(g, 1, torch.Generator().manual_seed(0))
    assert len(g) == 9
    children = torch.isclose(g.params["fruit_logits"].detach(), before["fruit_logits"][0])
    assert int(children.sum()) == 2
    assert not torch.isclose(g.means[children], before["means"][0]).all(1).any()  # drawn around it, not on it
    torch.testing.assert_close(g.params["log_scales"].detach()[children],
                               (before["log_scales"][0] - math.log(SPLIT_SHRINK)).expand(2, 3))


# --- the field view ------------------------------------------------------------------------------
def brute_force(field_args, points):
    means, quats, scales, opacities, fruit, rgb = field_args
    cov = covariances(quats, scales)
    prec = torch.linalg.inv(cov)
    thin = torch.linalg.eigvalsh(cov)[:, 0].sqrt()
    o = opacities.clamp(max=0.99)
    peak = -torch.log1p(-o) / (math.sqrt(2 * math.pi) * thin)
    d = points[:, None] - means[None]
    m2 = torch.einsum("pgi,gij,pgj->pg", d, prec, d)
    d2max = torch.minimum(torch.full_like(o, 9.0), 2 * torch.log((o * 255).clamp_min(1.0)))
    w = peak * torch.exp(-0.5 * m2) * (m2 <= d2max)
    dens = w.sum(1)
    return dens, (w * fruit).sum(1) / dens.clamp_min(1e-30)


@pytest.mark.parametrize("kernel", ["torch", "c"])
def test_query_matches_brute_force_and_is_chunking_invariant(kernel):
    g = random_gaussians(300, seed=1)
    args = (g.means.detach().double(), g.params["quats"].detach().double(), g.scales.detach().double(),
            g.opacities.detach().double(), g.fruit_prob.detach().double(), torch.rand(300, 3, dtype=torch.float64))
    args[2][:3] *= 30  # a few large Gaussians land on coarser grid levels
    bounds = ROI((-1, -1, -1), (1, 1, 1))
    field = SplatField(*args, bounds, FieldSettings(chunk_pairs=10_000_000, kernel=kernel))
    pts = torch.rand(4000, 3, dtype=torch.float64) * 2.2 - 1.1
    dens, fruit, rgb = field.query(pts)
    ref_d, ref_f = brute_force(args, pts)
    inside = torch.from_numpy(bounds.contains(pts.numpy()))
    assert float(ref_d[inside].max()) > 1.0
    torch.testing.assert_close(dens[inside], ref_d[inside], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fruit[inside & (ref_d > 0)], ref_f[inside & (ref_d > 0)], rtol=1e-7, atol=1e-9)
    small = SplatField(*args, bounds, FieldSettings(chunk_pairs=97, kernel=kernel))
    parts = [small.query(c) for c in pts.split(333)]
    for a, b in zip((dens, fruit, rgb), (torch.cat([p[i] for p in parts]) for i in range(3))):
        assert torch.equal(a, b)


def test_compiled_query_and_support_match_the_torch_path_in_float32():
    """What the exporter runs on a trained model (float32 Gaussians, prefiltered, a support test) is the same with
    the kernel as with the pure-torch path: the kernel sums in float64, so only float32 rounding separates them."""
    g = random_gaussians(2000, seed=3)
    args = (g.means.detach(), g.params["quats"].detach(), g.scales.detach() / 2, g.opacities.detach(),
            g.fruit_prob.detach(), torch.rand(2000, 3))
    args[2][:20] *= 40
    bounds = ROI((-1, -1, -1), (1, 1, 1))
    fields = [SplatField(*args, bounds, FieldSettings(kernel=k)).prefiltered(0.01) for k in ("torch", "c")]
    pts = torch.rand(20000, 3) * 2.2 - 1.1
    (d_t, f_t, c_t), (d_c, f_c, c_c) = (f.query(pts) for f in fields)
    assert d_c.dtype == torch.float32 and float((d_t > 0).float().mean()) > 0.5
    torch.testing.assert_close(d_c, d_t, rtol=1e-5, atol=1e-6)
    dense = d_t > 1e-3 * float(d_t.max())
    torch.testing.assert_close(f_c[dense], f_t[dense], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(c_c[dense], c_t[dense], rtol=1e-4, atol=1e-5)
    near_t, near_c = (f.fruit_support(pts, 0.8) for f in fields)
    assert near_c.dtype == torch.bool and 0 < int(near_t.sum()) < len(pts)
    assert torch.equal(near_c, near_t)


def test_empty_space_has_no_density_and_no_fruit():
    g = random_gaussians(20)
    field = SplatField(g.means.detach(), g.params["quats"].detach(), g.scales.detach(), g.opacities.detach(),
                       g.fruit_prob.detach(), torch.rand(20, 3), ROI((-5, -5, -5), (5, 5, 5)), FieldSettings())
    dens, fruit, _ = field.query(torch.tensor([[4.9, 4.9, 4.9]]))
    assert float(dens) == 0.0 and float(fruit) == 0.0


def test_prefiltered_field_still_sees_thin_gaussians_on_a_coarse_grid():
    """A Gaussian far thinner than the grid spacing must not fall between grid points."""
    means = torch.zeros(1, 3)
    quats = torch.tensor([[1.0, 0, 0, 0]])
    scales = torch.tensor([[0.2, 0.2, 0.001]])
    field = SplatField(means, quats, scales, torch.tensor([0.95]), torch.tensor([1.0]), torch.ones(1, 3),
                       ROI((-1, -1, -1), (1, 1, 1)), FieldSettings())
    spacing = 0.05
    grid = torch.tensor([[0.0, 0.0, spacing / 2]])  # the nearest grid point is half a spacing off the plane
    alpha = lambda f: float(1 - torch.exp(-f.query(grid)[0] * spacing))
    assert alpha(field) < 0.01
    assert alpha(field.prefiltered(spacing)) > 0.5


# --- training, checkpoints, files ------------------------------------------------------------------
def test_short_fit_lowers_the_loss_and_logs_curves(trained, capture):
    backend, rec = trained
    loss = rec.values["train/loss"]
    assert np.mean(loss[-20:]) < np.mean(loss[:10])
    untrained = SplatBackend(dataclasses.replace(TINY, steps=1))
    fit(untrained, capture, progress=False)
    # 120 steps on 8 tiny views: ~2 dB over the start (1.5 dB is 30 % less squared error), whatever the seed
    assert backend.evaluate(capture)["psnr"] > untrained.evaluate(capture)["psnr"] + 1.5
    assert "train/gaussians" in rec.values and "train/psnr" in rec.values


def test_save_load_reproduces_renders(trained, capture, tmp_path):
    backend, _ = trained
    path = backend.save(tmp_path / "model.pt")
    loaded = SplatBackend().load(path)
    a, b = backend.render(capture.cameras, 1), loaded.render(capture.cameras, 1)
    for k in ("rgb", "fruit", "depth", "alpha"):
        np.testing.assert_array_equal(a[k], b[k])


def test_an_interrupted_and_resumed_fit_equals_an_uninterrupted_one(capture, tmp_path):
    """Ctrl-C at step 57, between two refinements and across a resolution stage, leaves a checkpoint; resuming
    from it gives the very Gaussians and Adam moments of a fit never interrupted (view order, crops, split
    samples and the densifier's gradient sums continue where they stopped)."""
    cfg = dataclasses.replace(TINY, schedule=[ScheduleStage(0.0, 2, 0), ScheduleStage(0.5, 1, 24)])
    whole, resumed, rec = interrupted_and_resumed(lambda: SplatBackend(cfg), capture, 57, tmp_path / "partial.pt")
    assert resumed.step == cfg.steps and len(rec.values["train/loss"]) == cfg.steps - 58
    a, b = whole.state_dict(training=True), resumed.state_dict(training=True)
    assert len(whole.gaussians) == len(resumed.gaussians)
    for k in PARAMS:
        torch.testing.assert_close(a["params"][k], b["params"][k], rtol=0, atol=0, msg=k)
        torch.testing.assert_close(a["optimizers"][k]["state"][0]["exp_avg"], b["optimizers"][k]["state"][0]["exp_avg"],
                                   rtol=0, atol=0, msg=k)


def test_the_planned_steps_draw_each_full_resolution_pixel_as_often_as_full_res_passes_asks():
    """The default's 1,500 steps suffice at 256² (its last stage's 600 crops of 128² draw each of 90 views' pixels
    1.7 times); at 512² 90 views hold 1,440 such crops, which the last 40 % of the steps draw once in 3,600 steps.
    A schedule of whole views, or full_res_passes=0, runs the configured steps."""
    cfg = SplatConfig()
    views = {size: Cameras(np.tile(np.eye(4), (90, 1, 1)), size, size, size / 2, size / 2, size, size)
             for size in (256, 512)}
    assert (cfg.schedule[-1].crop, cfg.schedule[-1].from_fraction, cfg.full_res_passes) == (128, 0.6, 1.0)
    assert planned_steps(cfg, views[256]) == cfg.steps == 1500
    assert planned_steps(cfg, views[512]) == 3600
    assert planned_steps(dataclasses.replace(cfg, full_res_passes=2.0), views[512]) == 7200
    assert planned_steps(dataclasses.replace(cfg, full_res_passes=0.0), views[512]) == cfg.steps
    assert planned_steps(dataclasses.replace(cfg, schedule=[ScheduleStage(0.0, 1, 0)]), views[512]) == cfg.steps


def test_the_gaussian_cap_grows_with_the_views_side_above_cap_side_and_never_shrinks():
    """max_gaussians holds at 256² and below; 512² views (twice the side) plan twice the cap, at the last stage's
    scale; cap_side=0 keeps max_gaussians at any size. The backend's plan carries the cap with the steps."""
    cfg = SplatConfig()
    views = {size: Cameras(np.tile(np.eye(4), (90, 1, 1)), size, size, size / 2, size / 2, size, size)
             for size in (128, 256, 512)}
    assert (cfg.densify.max_gaussians, cfg.densify.cap_side) == (30000, 256)
    assert planned_cap(cfg, views[128]) == planned_cap(cfg, views[256]) == 30000
    assert planned_cap(cfg, views[512]) == 60000
    assert planned_cap(dataclasses.replace(cfg, densify=DensifyConfig(cap_side=0)), views[512]) == 30000
    # a schedule that ends at half resolution trains 512² views at 256²
    assert planned_cap(dataclasses.replace(cfg, schedule=[ScheduleStage(0.0, 2, 0)]), views[512]) == 30000
    planned = SplatBackend(cfg).plan(views[512])
    assert (planned.steps, planned.densify.max_gaussians) == (3600, 60000)
    assert cfg.densify.max_gaussians == 30000  # the plan is a new config


def test_a_fit_on_crops_runs_the_steps_its_views_need(capture):
    """8 views of 48 x 36 hold 24 crops of 24², which the last half of the steps draws once in 48 steps: a fit
    configured for 10 runs 48, and its config, step and report say so."""
    cfg = dataclasses.replace(TINY, steps=10, schedule=[ScheduleStage(0.0, 2, 0), ScheduleStage(0.5, 1, 24)])
    backend = SplatBackend(cfg)
    report = fit(backend, capture, progress=False)
    assert report.steps == backend.step == backend.cfg.steps == 48


def test_3dgs_ply_has_the_standard_properties_in_the_input_frame(trained, tmp_path):
    backend, _ = trained
    path = backend.save_ply(tmp_path / "gaussians.ply")
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    names = [l.split()[-1] for l in lines if l.startswith("property")]
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    assert n == len(backend.gaussians)
    for name in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                 "rot_0", "rot_1", "rot_2", "rot_3", "fruit_logit"):
        assert name in names
    data = np.frombuffer(body, dtype="<f4").reshape(n, len(names))
    xyz = data[:, [names.index(c) for c in "xyz"]]
    expected = backend.to_model.inverse().apply_points(backend.gaussians.means.detach().double().numpy())
    np.testing.assert_allclose(xyz, expected, rtol=1e-5, atol=1e-5)
    scale0 = data[:, names.index("scale_0")]
    np.testing.assert_allclose(np.exp(scale0), backend.gaussians.scales[:, 0].detach().numpy() / backend.to_model.scale,
                               rtol=1e-4)


def test_the_backends_field_is_one_the_shared_exporter_samples(trained, capture):
    from fruitsplat.export import ExportConfig, export_fruit_cloud

    backend, _ = trained
    field, roi, to_world = backend.field(capture)
    cloud, stats = export_fruit_cloud(field, roi, ExportConfig(voxel_size=0.05, density_threshold=0.01,
                                                                fruit_threshold=0.0, progress=False),
                                      to_world=to_world)
    assert stats.n_dense > 0 and len(cloud) > 0
    assert capture.roi.contains(cloud.points).all()


def test_export_walking_bricks_keeps_the_same_cloud():
    """The fruit Gaussians' boxes bound where fruit_prob reaches the threshold: skipping the grid bricks
    they miss leaves the cloud unchanged."""
    from fruitsplat.export import ExportConfig, export_fruit_cloud

    g = random_gaussians(400, seed=2)
    field = SplatField(g.means.detach(), g.params["quats"].detach(), g.scales.detach() / 3, g.opacities.detach(),
                       g.fruit_prob.detach(), torch.rand(400, 3), ROI((-1, -1, -1), (1, 1, 1)), FieldSettings())
    threshold = float(torch.quantile(g.fruit_prob.detach(), 0.9))  # a tenth of the Gaussians are fruit
    clouds = [export_fruit_cloud(field, ROI((-1, -1, -1), (1, 1, 1)),
                                 ExportConfig(voxel_size=0.02, density_threshold=0.01, fruit_threshold=threshold,
                                              brick_voxels=b, progress=False)) for b in (0, 8)]
    (full, full_stats), (fast, fast_stats) = clouds
    assert len(full) > 100 and full_stats.n_walked == -1
    assert 0 < fast_stats.n_walked < full_stats.n_grid / 2
    np.testing.assert_array_equal(fast.points, full.points)
    np.testing.assert_array_equal(fast.fruit_prob, full.fruit_prob)
