"""Gaussians + one pinhole camera -> image channels: EWA projection, block binning, front-to-back compositing.

A functional API in the manner of gsplat, in pure PyTorch (CPU or CUDA tensors). `project` maps 3D
Gaussians to screen-space ellipses (autograd); `rasterize` bins them into B×B pixel blocks, sorts each
block's rows by depth and alpha-composites them with a hand-written backward (`_Composite`), which is
what makes it fast enough on a CPU (DESIGN §8). Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class Camera:
    """One pinhole view: world -> camera rotation/translation (OpenCV axes) and intrinsics in pixels."""

    R: torch.Tensor  # (3, 3) world -> camera
    t: torch.Tensor  # (3,)
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def crop(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """The camera of the sub-image with top-left pixel (x0, y0)."""
        return Camera(self.R, self.t, self.fx, self.fy, self.cx - x0, self.cy - y0, width, height)


@dataclass
class RasterSettings:
    """Numerical limits of the rasterizer (conf/backend/splat*.yaml: backend.raster)."""

    block: int = 4  # pixels per block side
    low_pass: float = 0.3  # pixels², added to every 2D covariance (EWA anti-aliasing)
    near: float = 0.01  # Gaussians nearer than this depth (model units) are culled
    alpha_min: float = 1.0 / 255.0  # contributions below this alpha are dropped
    alpha_max: float = 0.99  # alpha is clamped here so 1 - alpha never vanishes
    t_min: float = 1e-4  # a pixel stops compositing once its transmittance is below this
    fov_clamp: float = 1.3  # x/z, y/z are clamped to this multiple of the half field of view in the Jacobian


@dataclass
class Projected:
    """Screen-space Gaussians of one view, only those in front of the camera and on screen (V of N)."""

    ids: torch.Tensor  # (V,) long, index into the N Gaussians
    means2d: torch.Tensor  # (V, 2) pixels
    conics: torch.Tensor  # (V, 3) inverse 2D covariance (a, b, c): [[a, b], [b, c]], 1/pixels²
    depths: torch.Tensor  # (V,) camera z, model units
    opacities: torch.Tensor  # (V,)
    extents: torch.Tensor  # (V, 2) half width/height in pixels of the box where alpha >= alpha_min (no grad)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (w, x, y, z), any norm -> (N, 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def _matmul3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, i, k) @ (N, k, j) written as a broadcast sum: batched matmul of tiny matrices is slow on CPU."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(N, 4), (N, 3) -> (N, 3, 3) world covariances R S Sᵀ Rᵀ."""
    rs = quat_to_rotmat(quats) * scales.unsqueeze(-2)
    return _matmul3(rs, rs.transpose(-1, -2))


def project(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
            cam: Camera, settings: RasterSettings) -> Projected:
    """(N, 3) means, (N, 4) quats, (N, 3) scales, (N,) opacities -> the visible screen-space Gaussians."""
    p_cam = means @ cam.R.T + cam.t
    z = p_cam[:, 2]
    in_front = z > settings.near
    ids = torch.nonzero(in_front).squeeze(1)
    p_cam, z = p_cam.index_select(0, ids), z.index_select(0, ids)
    lim_x = settings.fov_clamp * 0.5 * cam.width / cam.fx
    lim_y = settings.fov_clamp * 0.5 * cam.height / cam.fy
    tx = (p_cam[:, 0] / z).clamp(-lim_x, lim_x) * z
    ty = (p_cam[:, 1] / z).clamp(-lim_y, lim_y) * z
    zero = torch.zeros_like(z)
    # Jacobian of the perspective projection at the (clamped) centre, times the world -> camera rotation
    jac = torch.stack([cam.fx / z, zero, -cam.fx * tx / z**2, zero, cam.fy / z, -cam.fy * ty / z**2], -1).reshape(-1, 2, 3)
    jw = _matmul3(jac, cam.R.to(means.dtype).expand(len(z), 3, 3))
    sigma = covariances(quats.index_select(0, ids), scales.index_select(0, ids))
    cov2d = _matmul3(_matmul3(jw, sigma), jw.transpose(-1, -2))
    a = cov2d[:, 0, 0] + settings.low_pass
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + settings.low_pass
    det = (a * c - b * b).clamp_min(1e-12)
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([cam.fx * p_cam[:, 0] / z + cam.cx, cam.fy * p_cam[:, 1] / z + cam.cy], -1)
    opa = opacities.index_select(0, ids)
    with torch.no_grad():  # opacity-aware extent: o·exp(-d²/2) >= alpha_min  <=>  d² <= 2 ln(o / alpha_min)
        d2 = (2 * torch.log(opa.clamp_max(settings.alpha_max) / settings.alpha_min)).clamp_min(0)
        extents = torch.stack([torch.sqrt(d2 * a), torch.sqrt(d2 * c)], -1)
        m = means2d.detach()
        on_screen = ((m[:, 0] + extents[:, 0] > 0) & (m[:, 0] - extents[:, 0] < cam.width)
                     & (m[:, 1] + extents[:, 1] > 0) & (m[:, 1] - extents[:, 1] < cam.height) & (d2 > 0))
        keep = torch.nonzero(on_screen).squeeze(1)
    return Projected(ids.index_select(0, keep), means2d.index_select(0, keep), conics.index_select(0, keep),
                     z.index_select(0, keep), opa.index_select(0, keep), extents.index_select(0, keep))


@dataclass
class Binning:
    """Rows (Gaussian, block) sorted by block, then by depth within a block."""

    gaussian: torch.Tensor  # (R,) index into Projected
    block: torch.Tensor  # (R,) block index, row-major over the (nby, nbx) block grid
    nbx: int
    nby: int


@torch.no_grad()
def bin_gaussians(proj: Projected, width: int, height: int, block: int) -> Binning:
    """Every (Gaussian, block) pair whose block meets the Gaussian's extent box, depth-sorted per block."""
    nbx, nby = math.ceil(width / block), math.ceil(height / block)
    order = torch.argsort(proj.depths)
    m, e = proj.means2d.detach().index_select(0, order), proj.extents.index_select(0, order)
    bx0 = torch.floor((m[:, 0] - e[:, 0]) / block).clamp(0, nbx - 1).long()
    bx1 = torch.floor((m[:, 0] + e[:, 0]) / block).clamp(0, nbx - 1).long()
    by0 = torch.floor((m[:, 1] - e[:, 1]) / block).clamp(0, nby - 1).long()
    by1 = torch.floor((m[:, 1] + e[:, 1]) / block).clamp(0, nby - 1).long()
    wx = bx1 - bx0 + 1
    counts = wx * (by1 - by0 + 1)
    g = torch.repeat_interleave(torch.arange(len(order), device=m.device), counts)
    first = torch.cumsum(counts, 0) - counts
    k = torch.arange(len(g), device=m.device) - first.index_select(0, g)
    w_g = wx.index_select(0, g)
    blk = (by0.index_select(0, g) + k // w_g) * nbx + bx0.index_select(0, g) + k % w_g
    blk, perm = torch.sort(blk, stable=True)  # stable: depth order survives within each block
    return Binning(order.index_select(0, g.index_select(0, perm)), blk, nbx, nby)


def _segments(block: torch.Tensor, n_blocks: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For rows sorted by block: (R,) index of each row's first and last row in its block."""
    counts = torch.bincount(block, minlength=n_blocks)
    ends = torch.cumsum(counts, 0)
    return (ends - counts).index_select(0, block), (ends - 1).index_select(0, block)


def _transmittance(alpha: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """(R, P) alphas of rows sorted by block and depth -> (R, P) transmittance in front of each row.

    A segmented exclusive cumsum of log(1 - alpha), in float64 so long segments keep their precision."""
    log_t = torch.log1p(-alpha.double())
    excl = torch.cumsum(log_t, 0) - log_t
    return torch.exp(excl - excl.index_select(0, first)).to(alpha.dtype)


class _Composite(torch.autograd.Function):
    """C_p = Σ_r α_rp T_rp f_r + T_final,p · bg over the rows r of pixel p's block, T the transmittance.

    Only the first `n_geom` feature channels pass gradients to alpha: the others (fruit, depth) are
    composited with detached weights, so they train their features but never the geometry.
    """

    @staticmethod
    def forward(ctx, alpha, feats, block, first, last, n_blocks: int, n_geom: int, background):
        trans = _transmittance(alpha, first)
        weights = alpha * trans  # (R, P)
        n_pix, n_ch = alpha.shape[1], feats.shape[1]
        out = torch.zeros(n_blocks, n_pix, n_ch, dtype=feats.dtype, device=feats.device)
        out.index_add_(0, block, weights.unsqueeze(-1) * feats.unsqueeze(1))
        log_final = torch.zeros(n_blocks, n_pix, dtype=torch.float64, device=alpha.device)
        log_final.index_add_(0, block, torch.log1p(-alpha.double()))
        t_final = torch.exp(log_final).to(alpha.dtype)
        out = out + t_final.unsqueeze(-1) * background
        ctx.save_for_backward(alpha, feats, block, first, last, trans, t_final, background)
        ctx.n_geom = n_geom
        return out, t_final

    @staticmethod
    def backward(ctx, g_out, g_final):
        alpha, feats, block, first, last, trans, t_final, background = ctx.saved_tensors
        k = ctx.n_geom
        weights = alpha * trans
        g_rows = g_out.index_select(0, block)  # (R, P, C)
        g_feats = (weights.unsqueeze(-1) * g_rows).sum(1)
        g_alpha = None
        if ctx.needs_input_grad[0]:
            dot = (g_rows[..., :k] * feats[:, None, :k]).sum(-1)  # (R, P): dL/dC · f_r, geometry channels
            q = (weights * dot).double()
            cq = torch.cumsum(q, 0)
            behind = cq.index_select(0, last) - cq  # Σ of q over the rows behind r in its block
            g_t = (g_out[..., :k] * background[:k]).sum(-1)
            if g_final is not None:
                g_t = g_t + g_final
            behind = behind + (t_final * g_t).double().index_select(0, block)
            g_alpha = (trans * dot - (behind / (1 - alpha.double())).to(alpha.dtype))
        return g_alpha, g_feats, None, None, None, None, None, None


def rasterize(proj: Projected, features: torch.Tensor, cam: Camera, settings: RasterSettings, n_geom: int,
              background: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite the projected Gaussians' features front to back.

    features (V, C) per projected Gaussian; the first `n_geom` channels train geometry, the rest use
    detached weights. background (C,) shows through the transmittance (default 0).
    Returns image (H, W, C) and alpha (H, W) = 1 - final transmittance.
    """
    B, W, H = settings.block, cam.width, cam.height
    n_ch = features.shape[1]
    background = torch.zeros(n_ch, dtype=features.dtype, device=features.device) if background is None else background
    bins = bin_gaussians(proj, W, H, B)
    n_blocks = bins.nbx * bins.nby
    dev, dt = features.device, features.dtype
    # pixel centres of every block, (n_blocks, P, 2)
    off = torch.arange(B, device=dev, dtype=dt) + 0.5
    local = torch.stack(torch.meshgrid(off, off, indexing="xy"), -1).reshape(-1, 2)  # (P, 2) x, y
    bxy = torch.stack([torch.arange(n_blocks, device=dev) % bins.nbx, torch.arange(n_blocks, device=dev) // bins.nbx], -1)
    pix = bxy.to(dt).unsqueeze(1) * B + local

    def alphas(g: torch.Tensor, blk: torch.Tensor, means2d, conics, opacities) -> torch.Tensor:
        d = pix.index_select(0, blk) - means2d.index_select(0, g).unsqueeze(1)  # (R, P, 2)
        con = conics.index_select(0, g)
        power = -0.5 * (con[:, None, 0] * d[..., 0] ** 2 + con[:, None, 2] * d[..., 1] ** 2) - con[:, None, 1] * d[..., 0] * d[..., 1]
        a = (opacities.index_select(0, g).unsqueeze(1) * torch.exp(power.clamp_max(0))).clamp_max(settings.alpha_max)
        return a

    with torch.no_grad():  # pass 1: which (row, pixel) terms count at all (alpha large enough, pixel not saturated)
        a0 = alphas(bins.gaussian, bins.block, proj.means2d, proj.conics, proj.opacities)
        a0 = torch.where(a0 >= settings.alpha_min, a0, torch.zeros_like(a0))
        first0, _ = _segments(bins.block, n_blocks)
        live = (a0 > 0) & (_transmittance(a0, first0) >= settings.t_min)
        rows = torch.nonzero(live.any(1)).squeeze(1)
        live = live.index_select(0, rows)
        g, blk = bins.gaussian.index_select(0, rows), bins.block.index_select(0, rows)
        first, last = _segments(blk, n_blocks)
    a = alphas(g, blk, proj.means2d, proj.conics, proj.opacities) * live
    out, t_final = _Composite.apply(a, features.index_select(0, g), blk, first, last, n_blocks, n_geom, background)
    # (n_blocks, P, C) -> (H, W, C), cropping the blocks' overhang past the image edge
    img = out.reshape(bins.nby, bins.nbx, B, B, n_ch).permute(0, 2, 1, 3, 4).reshape(bins.nby * B, bins.nbx * B, n_ch)
    alpha = 1 - t_final.reshape(bins.nby, bins.nbx, B, B).permute(0, 2, 1, 3).reshape(bins.nby * B, bins.nbx * B)
    return img[:H, :W], alpha[:H, :W]
