"""The splatting rasterizer against a dense, obviously-correct autograd reference (every Gaussian × every pixel)."""

import math
import os

import pytest
import torch

from fruitsplat.backends import kernels
from fruitsplat.errors import ConfigError
from fruitsplat.backends.splat.rasterize import (Camera, RasterSettings, bin_gaussians, composite_kernel, project,
                                                  rasterize)
from fruitsplat.backends.splat.reference import reference_render

HAS_CC = kernels.compiler() is not None
C_PATH = pytest.param("c", marks=pytest.mark.skipif(not HAS_CC, reason="no C compiler"))


@pytest.fixture(autouse=True)
def float64():
    """Tight tolerances need float64; restored afterwards so other test modules keep float32."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def random_problem(seed, n=12):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.6, 0.6, 0.5]) + torch.tensor([0.0, 0.0, 3.0])
    means[0] = torch.tensor([0.1, 0.0, -1.0])  # behind the camera
    means[1] = torch.tensor([4.0, 0.2, 3.0])  # off-screen to the right
    means[2] = torch.tensor([0.0, 0.0, 2.0])  # overlapping in depth with 3
    means[3] = torch.tensor([0.02, 0.01, 2.05])
    means[4] = torch.tensor([1.6, 0.0, 3.0])  # straddling the image edge
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.5 - 1.8)
    scales[5] = torch.tensor([0.3, 0.002, 0.2])  # very thin
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    opacities[2] = 0.999  # nearly opaque: hits the alpha clamp and early termination behind it
    feats = torch.rand(n, 5, generator=g)
    ang = 0.1
    Rc = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    cam = Camera(Rc, torch.tensor([0.05, -0.02, 0.1]), fx=24.0, fy=22.0, cx=13.0, cy=9.5, width=26, height=19)
    return means, quats, scales, opacities, feats, cam


def fast_render(means, quats, scales, opacities, feats, cam, s, n_geom, background):
    proj = project(means, quats, scales, opacities, cam, s)
    return rasterize(proj, feats.index_select(0, proj.ids), cam, s, n_geom, background)


@pytest.mark.parametrize("path", ["torch", C_PATH])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("block,depth_stage,t_min", [(4, 32, 1e-4), (5, 32, 1e-4), (4, 1, 0.05)])
def test_forward_and_gradients_match_dense_reference(seed, block, depth_stage, t_min, path):
    """Both compositing paths: the pure-torch one and the compiled kernel. depth_stage=1 makes the torch path's
    pass 1 walk the rows in many stages; t_min=0.05 saturates many pixels, so early termination and closing
    saturated blocks both matter."""
    s = RasterSettings(block=block, depth_stage=depth_stage, t_min=t_min, kernel=path)
    n_geom = 3
    background = torch.tensor([0.2, 0.4, 0.6, 0.0, 0.0])
    leaves = [t.clone().requires_grad_(True) for t in random_problem(seed)[:5]]
    cam = random_problem(seed)[5]
    weights_img = torch.rand(cam.height, cam.width, 5, generator=torch.Generator().manual_seed(seed + 10))
    weights_a = torch.rand(cam.height, cam.width, generator=torch.Generator().manual_seed(seed + 20))

    def grads(render):
        img, alpha = render(*leaves, cam, s, n_geom, background)
        loss = (img * weights_img).sum() + (alpha * weights_a).sum()
        return img.detach(), alpha.detach(), torch.autograd.grad(loss, leaves)

    img_f, a_f, g_f = grads(fast_render)
    img_r, a_r, g_r = grads(reference_render)
    assert float(a_r.max()) > 0.5, "the problem should cover some pixels well"
    torch.testing.assert_close(img_f, img_r, atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(a_f, a_r, atol=1e-10, rtol=1e-8)
    for name, gf, gr in zip(("means", "quats", "scales", "opacities", "features"), g_f, g_r):
        assert float(gr.abs().max()) > 0, f"reference {name} gradient is zero: the test would not see a bug"
        torch.testing.assert_close(gf, gr, atol=1e-9, rtol=1e-6, msg=lambda m: f"{name}: {m}")


def test_culls_gaussians_behind_and_far_off_screen():
    means, quats, scales, opacities, feats, cam = random_problem(0)
    proj = project(means, quats, scales, opacities, cam, RasterSettings())
    assert 0 not in proj.ids.tolist()  # behind the camera
    assert 1 not in proj.ids.tolist()  # its whole extent lies right of the image


def test_the_cheap_screen_test_before_the_covariances_drops_only_gaussians_the_exact_test_drops(monkeypatch):
    """project() computes covariances only for Gaussians whose bounded box meets the screen: the kept Gaussians
    and their screen values must be those of the exact test alone, for long, thin and wide Gaussians whose
    centres lie off screen but whose boxes reach in, on a crop (where most are culled)."""
    from fruitsplat.backends.splat import rasterize as raster
    g = torch.Generator().manual_seed(5)
    n = 4000
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.5, 1.5, 1.0]) + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 1.2 - 2.5)
    opacities = torch.rand(n, generator=g)
    cam = random_problem(0)[5].crop(6, 4, 12, 9)
    s = RasterSettings()
    fast = project(means, quats, scales, opacities, cam, s)
    monkeypatch.setattr(raster, "may_meet_screen", lambda p_cam, *rest: p_cam[:, 2] > s.near)
    exact = project(means, quats, scales, opacities, cam, s)
    assert len(fast.ids) < 0.5 * n, "the crop should cull most Gaussians"
    m = exact.means2d
    off = (m[:, 0] < 0) | (m[:, 0] > cam.width) | (m[:, 1] < 0) | (m[:, 1] > cam.height)
    assert int(off.sum()) > 20, "some kept Gaussians should reach in from off screen: the bound must keep them"
    assert torch.equal(fast.ids, exact.ids)
    for name in ("means2d", "conics", "depths", "opacities", "extents"):
        assert torch.equal(getattr(fast, name), getattr(exact, name)), name


def test_fruit_channel_leaves_geometry_gradients_zero():
    """Channels past n_geom are composited with detached weights: a fruit loss moves fruit features only."""
    means, quats, scales, opacities, feats, cam = random_problem(3)
    leaves = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, feats)]
    img, alpha = fast_render(*leaves, cam, RasterSettings(), 3, None)
    fruit_loss = torch.nn.functional.binary_cross_entropy(img[..., 3].clamp(1e-6, 1 - 1e-6),
                                                          torch.rand(cam.height, cam.width))
    g = torch.autograd.grad(fruit_loss, leaves, allow_unused=True)
    for name, gi in zip(("means", "quats", "scales", "opacities"), g[:4]):
        assert gi is None or float(gi.abs().max()) == 0.0, name
    assert float(g[4][:, 3].abs().max()) > 0  # the fruit feature itself learns
    assert float(g[4][:, :3].abs().max()) == 0.0


def test_empty_pixels_render_no_fruit_and_background():
    means, quats, scales, opacities, feats, cam = random_problem(1)
    bg = torch.tensor([0.3, 0.3, 0.3, 0.0, 0.0])
    leaves = [t[:1].clone().requires_grad_(True) for t in (means, quats, scales, opacities, feats)]
    img, alpha = fast_render(*leaves, cam, RasterSettings(), 3, bg)
    assert float(alpha.detach().max()) == 0.0  # the only Gaussian is behind the camera
    assert torch.all(img[..., 3] == 0) and torch.allclose(img[..., :3], bg[:3].expand_as(img[..., :3]))
    (img.sum() + alpha.sum()).backward()  # a view with nothing in it still trains: zero gradients, no error
    assert all(t.grad is None or float(t.grad.abs().max()) == 0.0 for t in leaves)


def test_float32_alpha_stays_exact_for_long_gaussians_far_from_their_mean_on_a_4000_px_image():
    """A row's log-alpha is expanded around its block's origin. For a streak thousands of pixels long seen far
    from its mean the expansion's terms are ~1e5 and cancel, which float32 cannot carry: the coefficients are
    formed in float64 even when the image is rendered in float32. Here a 45° streak through a 4000 × 4000 px
    view is rendered in a 64 × 32 window 2,800 px from its mean (the dense reference cannot afford all 16 M pixels)."""
    full = Camera(torch.eye(3), torch.zeros(3), fx=2000.0, fy=2000.0, cx=2000.0, cy=2000.0, width=4000, height=4000)
    cam = full.crop(3000, 3000, 64, 32)
    means = torch.tensor([[-2.0, -2.0, 4.0]])  # pixel (1000, 1000)
    quats = torch.tensor([[math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)]])  # long axis along the diagonal
    scales = torch.tensor([[3.0, 0.004, 0.01]])  # 1,500 px long, 2 px thin
    opacities = torch.tensor([0.9])
    feats = torch.rand(1, 4, generator=torch.Generator().manual_seed(0))
    s = RasterSettings()
    args = (means, quats, scales, opacities, feats)
    _, alpha_ref = reference_render(*args, cam, s, 3, torch.zeros(4))
    cam32 = Camera(cam.R.float(), cam.t.float(), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    _, alpha32 = fast_render(*(t.float() for t in args), cam32, s, 3, torch.zeros(4, dtype=torch.float32))
    assert float(alpha_ref.max()) > 0.05
    assert float((alpha32.double() - alpha_ref).abs().max()) < 1e-5 * float(alpha_ref.max())


def crowded_problem(n=3000, seed=0):
    """A float32 view the size of a training crop with thousands of overlapping Gaussians: long blocks, saturated
    pixels, Gaussians on the alpha clamp."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 2.0, 1.0]) + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.6 - 2.6)
    opacities = torch.rand(n, generator=g) * 0.98 + 0.01
    feats = torch.rand(n, 5, generator=g)
    cam = Camera(torch.eye(3).float(), torch.zeros(3).float(), fx=70.0, fy=70.0, cx=48.0, cy=40.0, width=96, height=80)
    return [t.float() for t in (means, quats, scales, opacities, feats)], cam


def test_kernel_matches_torch_path_in_float32_on_a_crowded_view():
    """The trainer's case: float32 tensors, thousands of Gaussians per view. Both paths form the same float64
    coefficients; they differ only in where float32 rounding happens."""
    if not HAS_CC:
        pytest.skip("no C compiler")
    leaves, cam = crowded_problem()
    bg = torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0], dtype=torch.float32)
    w = torch.rand(cam.height, cam.width, 5, generator=torch.Generator().manual_seed(1)).float()
    out = {}
    for path in ("torch", "c"):
        params = [t.clone().requires_grad_(True) for t in leaves]
        img, alpha = fast_render(*params, cam, RasterSettings(kernel=path), 3, bg)
        loss = (img * w).sum() + alpha.sum()
        out[path] = (img.detach(), alpha.detach(), torch.autograd.grad(loss, params))
    assert float(out["torch"][1].mean()) > 0.5, "the view should be mostly covered"
    torch.testing.assert_close(out["c"][0], out["torch"][0], atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(out["c"][1], out["torch"][1], atol=2e-5, rtol=1e-4)
    for name, gc, gt in zip(("means", "quats", "scales", "opacities", "features"), out["c"][2], out["torch"][2]):
        scale = float(gt.abs().max())
        assert scale > 0, name
        assert float((gc - gt).abs().max()) < 1e-3 * scale, name


@pytest.mark.skipif(not HAS_CC, reason="no C compiler")
@pytest.mark.parametrize("block", [4, 5])
def test_kernel_binning_gives_the_torch_binnings_rows_in_the_same_order(block):
    leaves, cam = crowded_problem()
    proj = project(*leaves[:4], cam, RasterSettings())
    ref = bin_gaussians(proj, cam.width, cam.height, block)
    fast = bin_gaussians(proj, cam.width, cam.height, block, composite_kernel())
    assert len(ref.gaussian) > 10 * len(proj.ids)  # many blocks per Gaussian
    assert torch.equal(fast.gaussian, ref.gaussian) and torch.equal(fast.block, ref.block)
    counts = torch.bincount(ref.block, minlength=ref.nbx * ref.nby)
    assert torch.equal(fast.start, torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(counts, 0)]))


def test_without_a_compiler_auto_renders_with_torch_and_c_says_why(monkeypatch, tmp_path, capfd):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("FRUITSPLAT_CACHE", str(tmp_path))
    kernels.load.cache_clear()
    try:
        means, quats, scales, opacities, feats, cam = random_problem(0)
        auto, _ = fast_render(means, quats, scales, opacities, feats, cam, RasterSettings(kernel="auto"), 3, None)
        torch_img, _ = fast_render(means, quats, scales, opacities, feats, cam, RasterSettings(kernel="torch"), 3, None)
        assert torch.equal(auto, torch_img)
        assert "no C compiler found" in capfd.readouterr().err
        with pytest.raises(ConfigError, match="backend.kernel=c"):
            fast_render(means, quats, scales, opacities, feats, cam, RasterSettings(kernel="c"), 3, None)
        assert not list(tmp_path.rglob("*.so"))
    finally:
        kernels.load.cache_clear()


@pytest.mark.skipif(not HAS_CC, reason="no C compiler")
def test_an_edited_kernel_source_is_rebuilt_not_reused(monkeypatch, tmp_path):
    """A library is cached by a digest of its source: a changed kernel must never load the old build."""
    source = tmp_path / "composite.c"
    source.write_text((kernels.SOURCES / "composite.c").read_text())
    monkeypatch.setattr(kernels, "SOURCES", tmp_path)
    monkeypatch.setenv("FRUITSPLAT_CACHE", str(tmp_path / "cache"))
    built = tmp_path / "cache" / "kernels" / str(os.getuid())
    kernels.load.cache_clear()
    try:
        assert composite_kernel() is not None
        first = set(built.glob("*.so"))
        kernels.load.cache_clear()
        assert composite_kernel() is not None and set(built.glob("*.so")) == first  # reused
        source.write_text(source.read_text() + "\n/* edited */\n")
        kernels.load.cache_clear()
        assert composite_kernel() is not None
        assert len(set(built.glob("*.so")) - first) == 1
        assert not list(built.glob(".*"))  # no temporary left behind
    finally:
        kernels.load.cache_clear()
