"""Gaussians + one pinhole camera -> image channels: EWA projection, block binning, front-to-back compositing.

A functional API in the manner of gsplat, in pure PyTorch (CPU or CUDA tensors). `project` maps 3D
Gaussians to screen-space ellipses (autograd); `rasterize` bins them into B×B pixel blocks, sorts each
block's rows by depth and alpha-composites them with a hand-written backward (`_Composite`), which is
what makes it fast enough on a CPU (README, "Backends"). Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch.profiler import record_function  # named scopes for experiments/profile_run.py; ~1 µs when off

from fruitsplat.backends import kernels
from fruitsplat.backends.kernels import c_int, f64, i64, ptr


KERNEL_SCRATCH = 1 << 26  # doubles (512 MB): the backward's per-thread gradient copies stay under this


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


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
    """Numerical limits of the rasterizer. They are constants, not config: no capture needs them changed, and the
    compositing kernel's scratch is sized for these block sides; tests pass their own to reach edge cases."""

    block: int = 4  # pixels per block side
    low_pass: float = 0.3  # pixels², added to every 2D covariance (EWA anti-aliasing)
    near: float = 0.01  # Gaussians nearer than this depth (model units) are culled
    alpha_min: float = 1.0 / 255.0  # contributions below this alpha are dropped
    alpha_max: float = 0.99  # alpha is clamped here so 1 - alpha never vanishes
    t_min: float = 1e-4  # a pixel stops compositing once its transmittance is below this
    fov_clamp: float = 1.3  # x/z, y/z are clamped to this multiple of the half field of view in the Jacobian
    depth_stage: int = 32  # pass 1 walks each block's rows in stages of this many, then doubling
    # binning and compositing on CPU tensors (backend.kernel): "auto" = kernels/composite.c where a C compiler builds
    # it, else the pure-torch path; "torch" = the pure-torch reference the kernel is tested against; "c" = the kernel
    kernel: str = "auto"


@dataclass
class Projected:
    """Screen-space Gaussians of one view, only those in front of the camera and on screen (V of N)."""

    ids: torch.Tensor  # (V,) long, index into the N Gaussians
    means2d: torch.Tensor  # (V, 2) pixels
    conics: torch.Tensor  # (V, 3) inverse 2D covariance (a, b, c): [[a, b], [b, c]], 1/pixels², always float64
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


def _clamped_xy(p_cam: torch.Tensor, cam: Camera, settings: RasterSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, 3) camera points -> x, y (V,) with x/z, y/z clamped to fov_clamp half fields of view (the Jacobian's)."""
    z = p_cam[:, 2]
    lim_x = settings.fov_clamp * 0.5 * cam.width / cam.fx
    lim_y = settings.fov_clamp * 0.5 * cam.height / cam.fy
    return (p_cam[:, 0] / z).clamp(-lim_x, lim_x) * z, (p_cam[:, 1] / z).clamp(-lim_y, lim_y) * z


def _extent_d2(opacities: torch.Tensor, settings: RasterSettings) -> torch.Tensor:
    """(V,) squared Mahalanobis radius where a Gaussian's alpha falls to alpha_min: o·exp(-d²/2) >= alpha_min <=>
    d² <= 2 ln(o / alpha_min); 0 for Gaussians fainter than alpha_min everywhere."""
    return (2 * torch.log(opacities.clamp_max(settings.alpha_max) / settings.alpha_min)).clamp_min(0)


@torch.no_grad()
def may_meet_screen(p_cam: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor, cam: Camera,
                    settings: RasterSettings) -> torch.Tensor:
    """(N, 3) camera points, (N, 3) scales, (N,) opacities -> (N,) bool, False only where `project`'s exact
    extent test drops the Gaussian for sure: in front of the near plane, with an extent box bounded through the
    largest scale. The 2D variance along x is j Σ jᵀ for the Jacobian's first row j (the rotation keeps its
    norm), at most |j|² · max scale²; so the exact box lies inside this one, and the covariances and conics
    (most of a step's projection cost, forward and backward) are computed only for the Gaussians of a crop."""
    z = p_cam[:, 2]
    in_front = z > settings.near
    z = z.clamp_min(settings.near)
    tx, ty = _clamped_xy(p_cam, cam, settings)
    var = scales.max(-1).values.square()
    a = (cam.fx / z).square() * (1 + (tx / z).square()) * var + settings.low_pass
    c = (cam.fy / z).square() * (1 + (ty / z).square()) * var + settings.low_pass
    d2 = _extent_d2(opacities, settings)
    # 1 % and one pixel beyond the bound: float32 rounding here must never cut a box the float64 test keeps
    ext_x, ext_y = 1.01 * torch.sqrt(d2 * a) + 1, 1.01 * torch.sqrt(d2 * c) + 1
    u = cam.fx * p_cam[:, 0] / z + cam.cx
    v = cam.fy * p_cam[:, 1] / z + cam.cy
    return (in_front & (d2 > 0) & (u + ext_x > 0) & (u - ext_x < cam.width)
            & (v + ext_y > 0) & (v - ext_y < cam.height))


def project(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
            cam: Camera, settings: RasterSettings) -> Projected:
    """(N, 3) means, (N, 4) quats, (N, 3) scales, (N,) opacities -> the visible screen-space Gaussians."""
    p_cam = means @ cam.R.T + cam.t
    ids = torch.nonzero(may_meet_screen(p_cam, scales, opacities, cam, settings)).squeeze(1)
    p_cam = p_cam.index_select(0, ids)
    z = p_cam[:, 2]
    tx, ty = _clamped_xy(p_cam, cam, settings)
    zero = torch.zeros_like(z)
    # Jacobian of the perspective projection at the (clamped) centre, times the world -> camera rotation
    jac = torch.stack([cam.fx / z, zero, -cam.fx * tx / z**2, zero, cam.fy / z, -cam.fy * ty / z**2], -1).reshape(-1, 2, 3)
    jw = _matmul3(jac, cam.R.to(means.dtype).expand(len(z), 3, 3))
    sigma = covariances(quats.index_select(0, ids).double(), scales.index_select(0, ids).double())
    # float64 from the 3D covariance to the conic: a long, thin Gaussian's covariance is nearly singular
    # (its thin variance is ~1e-6 of its long one, and a·c − b² cancels as much), which float32 cannot resolve
    jw = jw.double()
    cov2d = _matmul3(_matmul3(jw, sigma), jw.transpose(-1, -2))
    a = cov2d[:, 0, 0] + settings.low_pass
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + settings.low_pass
    det = (a * c - b * b).clamp_min(1e-12)
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([cam.fx * p_cam[:, 0] / z + cam.cx, cam.fy * p_cam[:, 1] / z + cam.cy], -1)
    opa = opacities.index_select(0, ids)
    with torch.no_grad():  # opacity-aware extent
        d2 = _extent_d2(opa, settings)
        extents = torch.stack([torch.sqrt(d2 * a), torch.sqrt(d2 * c)], -1).to(means.dtype)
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
    start: torch.Tensor | None = None  # (nbx * nby + 1,) first row of each block, where the kernel binned


@torch.no_grad()
def bin_gaussians(proj: Projected, width: int, height: int, block: int, lib=None) -> Binning:
    """Every (Gaussian, block) pair whose block meets the Gaussian's extent box, depth-sorted per block; by the
    compiled counting sort where `lib` (composite_kernel()) is given, the same rows in the same order."""
    nbx, nby = math.ceil(width / block), math.ceil(height / block)
    order = torch.argsort(proj.depths)
    m, e = proj.means2d.detach().index_select(0, order), proj.extents.index_select(0, order)
    bx0 = torch.floor((m[:, 0] - e[:, 0]) / block).clamp(0, nbx - 1).long()
    bx1 = torch.floor((m[:, 0] + e[:, 0]) / block).clamp(0, nbx - 1).long()
    by0 = torch.floor((m[:, 1] - e[:, 1]) / block).clamp(0, nby - 1).long()
    by1 = torch.floor((m[:, 1] + e[:, 1]) / block).clamp(0, nby - 1).long()
    if lib is not None:
        rect = torch.stack([bx0, bx1, by0, by1], 1).contiguous()
        n_rows = int(((bx1 - bx0 + 1) * (by1 - by0 + 1)).sum())
        start = torch.zeros(nbx * nby + 1, dtype=torch.int64)
        gauss, blk = torch.empty(n_rows, dtype=torch.int64), torch.empty(n_rows, dtype=torch.int64)
        if lib.fs_bin(len(order), nbx, nbx * nby, _ptr(order), _ptr(rect), _ptr(start), _ptr(gauss), _ptr(blk)):
            raise MemoryError("the binning kernel could not allocate its scratch memory")
        return Binning(gauss, blk, nbx, nby, start)
    wx = bx1 - bx0 + 1
    counts = wx * (by1 - by0 + 1)
    g = torch.repeat_interleave(torch.arange(len(order), device=m.device), counts)
    first = torch.cumsum(counts, 0) - counts
    k = torch.arange(len(g), device=m.device) - first.index_select(0, g)
    w_g = wx.index_select(0, g)
    blk = (by0.index_select(0, g) + k // w_g) * nbx + bx0.index_select(0, g) + k % w_g
    blk, perm = torch.sort(blk, stable=True)  # stable: depth order survives within each block
    return Binning(order.index_select(0, g.index_select(0, perm)), blk, nbx, nby)


def _block_starts(block: torch.Tensor, n_blocks: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For rows sorted by block: (n_blocks,) index of each block's first and last row (clamped into range
    for empty blocks, whose values nobody reads)."""
    counts = torch.bincount(block, minlength=n_blocks)
    ends = torch.cumsum(counts, 0)
    top = max(len(block) - 1, 0)
    return (ends - counts).clamp_max(top), (ends - 1).clamp(0, top)


def _cols(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (P, K), idx (R,) -> x[:, idx] (P, R). torch.gather with a broadcast index is 1.5-3x faster on a CPU
    than index_select along dim 1, which is the rasterizer's most frequent operation."""
    return torch.gather(x, 1, idx.expand(x.shape[0], -1))


def _exponent_coefs(means2d, conics, opacities, rows, block, nbx: int, B: int) -> torch.Tensor:
    """(6, R) coefficients of each row's log-alpha as a quadratic in the pixel offset (lx, ly) inside its block.

    With o = block origin − mean: log α = log opacity − ½ dᵀ conic d, d = o + (lx, ly), which expands to
    c0 + c1·lx + c2·ly + c3·lx² + c4·ly² + c5·lx·ly; the (P, R) exponent is then one matrix product.
    """
    dtype = means2d.dtype
    # float64 for the expansion itself: far from the mean its terms are ~1e5 and cancel to a log-alpha of ~1
    ca, cb, cc = (conics[:, j].index_select(0, rows).double() for j in range(3))
    ox = (block % nbx).double() * B - means2d[:, 0].index_select(0, rows).double()
    oy = (block // nbx).double() * B - means2d[:, 1].index_select(0, rows).double()
    log_o = torch.log(opacities.index_select(0, rows)).double()
    return torch.stack([log_o - 0.5 * (ca * ox * ox + 2 * cb * ox * oy + cc * oy * oy),
                        -(ca * ox + cb * oy), -(cb * ox + cc * oy), -0.5 * ca, -0.5 * cc, -cb]).to(dtype)


def _pixel_basis(B: int, dtype, device) -> torch.Tensor:
    """(P, 6) monomials [1, lx, ly, lx², ly², lx·ly] of the pixel centres' offsets inside a block."""
    off = torch.arange(B, device=device, dtype=dtype) + 0.5
    lx, ly = (t.reshape(-1) for t in torch.meshgrid(off, off, indexing="xy"))
    return torch.stack([torch.ones_like(lx), lx, ly, lx * lx, ly * ly, lx * ly], 1)


class _Composite(torch.autograd.Function):
    """C_p = Σ_r α_rp T_rp f_r + T_final,p · bg over the live rows r of pixel p's block, T the transmittance,
    α_rp = min(exp(basis_p · coef_r), alpha_max) where the (pixel, row) term is live.

    The transmittances come from pass 1 (`_live_terms`), which has already scanned the rows front to
    back, so the forward only weights and sums the features. Only the first `n_geom` feature channels
    pass gradients to alpha: the others (fruit, depth) are composited with detached weights, so they
    train their features but never the geometry.
    """

    @staticmethod
    def forward(ctx, coefs, feats, rows, block, live, trans, t_final, basis, n_geom: int, background, alpha_max: float):
        raw = torch.exp(basis @ coefs)  # (P, R)
        alpha = raw.clamp_max(alpha_max) * live.to(raw.dtype)  # a float mask: bool * float is 4x slower
        weights = alpha * trans
        f = feats.index_select(0, rows)  # (R, C)
        n_blocks = t_final.shape[1]
        out = torch.zeros(feats.shape[1], alpha.shape[0], n_blocks, dtype=feats.dtype, device=feats.device)
        for c in range(feats.shape[1]):
            out[c].index_add_(1, block, weights * f[:, c])
        out = out + t_final * background[:, None, None]
        ctx.save_for_backward(raw, alpha, trans, f, rows, block, t_final, background, live, basis)
        ctx.shapes = (len(feats), feats.shape[1], n_geom, alpha_max)
        return out, t_final.clone()  # t_final passes gradients to the alphas too (the rendered alpha)

    @staticmethod
    def backward(ctx, g_out, g_final):
        raw, alpha, trans, f, rows, block, t_final, background, live, basis = ctx.saved_tensors
        n_v, n_ch, k, alpha_max = ctx.shapes
        weights = alpha * trans
        g_feats_rows = torch.empty_like(f)
        dot = torch.zeros_like(alpha)  # dL/dC · f_r over the geometry channels
        for c in range(n_ch):
            g_rows = _cols(g_out[c], block)  # (P, R)
            g_feats_rows[:, c] = (weights * g_rows).sum(0)
            if c < k:
                dot += g_rows * f[:, c]
        g_feats = torch.zeros(n_v, n_ch, dtype=f.dtype, device=f.device).index_add_(0, rows, g_feats_rows)
        q = (weights * dot).double()
        cq = torch.cumsum(q, 1)
        g_t = (g_out[:k] * background[:k, None, None]).sum(0)
        if g_final is not None:
            g_t = g_t + g_final
        behind = cq  # (P, 0) when nothing is live
        if len(block):
            _, last = _block_starts(block, t_final.shape[1])
            # Σ of q over the rows behind r in its block, plus what the final transmittance passes on: one gather
            behind = _cols(_cols(cq, last) + (t_final * g_t).double(), block) - cq
        g_alpha = trans * dot - behind.to(alpha.dtype) / (1 - alpha)
        g_exponent = g_alpha * raw * ((raw < alpha_max) & live).to(raw.dtype)  # d raw / d exponent = raw
        return basis.T @ g_exponent, g_feats, None, None, None, None, None, None, None, None, None


@dataclass
class LiveTerms:
    """What pass 1 found: the rows that contribute, in block-then-depth order, and their transmittances."""

    rows: torch.Tensor  # (L,) index into the Binning's rows
    live: torch.Tensor  # (P, L) bool, the (pixel, row) terms that contribute
    trans: torch.Tensor  # (P, L) transmittance in front of each live term
    t_final: torch.Tensor  # (P, n_blocks) transmittance behind all rows: 1 - alpha of each pixel


@torch.no_grad()
def _live_terms(proj: Projected, bins: Binning, basis: torch.Tensor, s: RasterSettings) -> LiveTerms:
    """Pass 1, without gradients: which rows contribute at all, to which of their pixels, and through
    how much transmittance.

    A (pixel, row) term is live when its alpha reaches alpha_min and the pixel's transmittance in front
    of it is still >= t_min. Each block's rows are walked front to back in stages of doubling depth
    rank, and blocks whose pixels are all saturated are left out of later stages: behind a dense canopy
    most rows are never evaluated. The scan sums log(1 - alpha) in float64, so long blocks keep their
    precision; the segmented exclusive cumsum runs along the contiguous row axis.
    """
    n_blocks = bins.nbx * bins.nby
    B = s.block
    dev = basis.device
    counts = torch.bincount(bins.block, minlength=n_blocks)
    rank = torch.arange(len(bins.block), device=dev) - (torch.cumsum(counts, 0) - counts).index_select(0, bins.block)
    log_t = torch.zeros(basis.shape[0], n_blocks, dtype=torch.float64, device=dev)  # per block pixel
    open_block = torch.ones(n_blocks, dtype=torch.bool, device=dev)
    log_t_min = math.log(s.t_min)
    rows_out, live_out, trans_out = [], [], []
    lo, hi = 0, s.depth_stage
    max_rank = int(counts.max()) if len(counts) else 0
    while lo < max_rank:
        sel = torch.nonzero((rank >= lo) & (rank < hi) & open_block.index_select(0, bins.block)).squeeze(1)
        if len(sel) == 0:
            break
        blk = bins.block.index_select(0, sel)
        coefs = _exponent_coefs(proj.means2d.detach(), proj.conics.detach(), proj.opacities.detach(),
                                bins.gaussian.index_select(0, sel), blk, bins.nbx, B)
        a = torch.exp(basis @ coefs).clamp_max_(s.alpha_max)
        a = a * (a >= s.alpha_min).to(a.dtype)
        first, _ = _block_starts(blk, n_blocks)
        la = torch.log1p(-a).double()  # each term is precise in float32; only their sums need float64
        excl = torch.cumsum(la, 1) - la
        # the segmented scan: rebase each block at its first row onto what earlier stages left, in one gather
        log_trans = excl + _cols(log_t - _cols(excl, first), blk)
        live = (a > 0) & (log_trans >= log_t_min)
        log_t.index_add_(1, blk, la * live.to(la.dtype))
        keep = torch.nonzero(live.any(0)).squeeze(1)
        rows_out.append(sel.index_select(0, keep))
        live_out.append(_cols(live, keep))
        trans_out.append(torch.exp(_cols(log_trans, keep)).to(basis.dtype))
        open_block &= ~(log_t < log_t_min).all(0)
        lo, hi = hi, 2 * hi
    t_final = torch.exp(log_t).to(basis.dtype)
    if not rows_out:
        return LiveTerms(torch.zeros(0, dtype=torch.long, device=dev),
                         torch.zeros(basis.shape[0], 0, dtype=torch.bool, device=dev),
                         torch.zeros(basis.shape[0], 0, dtype=basis.dtype, device=dev), t_final)
    rows = torch.cat(rows_out)
    order = torch.argsort(rows)  # back to block-then-depth order
    return LiveTerms(rows.index_select(0, order), _cols(torch.cat(live_out, 1), order),
                     _cols(torch.cat(trans_out, 1), order), t_final)


class _KernelComposite(torch.autograd.Function):
    """What `_live_terms` + `_Composite` compute, in one compiled pass per block (composite.c), in float64.

    Takes the projected Gaussians themselves, means2d (V, 2), conics (V, 3), opacities (V,), feats (V, C), and every
    binned row: gauss (R,) and start (n_blocks + 1), the first row of each block. There is no pass 1: the kernel
    stops a pixel where its transmittance falls below t_min and a block where all of its pixels have, and nothing
    R-sized is kept for the backward but the rows themselves. Returns (C, P, n_blocks) features and
    (P, n_blocks) t_final.
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, gauss, start, background, nbx: int, B: int, n_geom: int,
                s: RasterSettings, lib):
        n_blocks, C = len(start) - 1, feats.shape[1]
        out = torch.empty(C, B * B, n_blocks, dtype=torch.float64)
        t_final = torch.empty(B * B, n_blocks, dtype=torch.float64)
        end = torch.empty(B * B, n_blocks, dtype=torch.int64)
        if lib.fs_composite_forward(nbx, n_blocks // nbx, B, C, _ptr(means2d), _ptr(conics), _ptr(opacities),
                                    _ptr(feats), _ptr(gauss), _ptr(start), _ptr(background), s.alpha_min, s.alpha_max,
                                    s.t_min, _ptr(out), _ptr(t_final), _ptr(end), torch.get_num_threads()):
            raise MemoryError("the compositing kernel could not allocate its block buffers")
        ctx.save_for_backward(means2d, conics, opacities, feats, gauss, start, background, t_final, end)
        ctx.args = (nbx, B, n_geom, s, lib)
        return out, t_final

    @staticmethod
    def backward(ctx, g_out, g_final):
        means2d, conics, opacities, feats, gauss, start, background, t_final, end = ctx.saved_tensors
        nbx, B, n_geom, s, lib = ctx.args
        n_blocks, (V, C) = len(start) - 1, feats.shape
        g_out = torch.zeros(C, B * B, n_blocks, dtype=torch.float64) if g_out is None else g_out.double().contiguous()
        g_final = None if g_final is None else g_final.double().contiguous()
        grads = [torch.empty_like(t) for t in (means2d, conics, opacities, feats)]
        # each thread sums into a (V, 6 + C) copy of its own: at most KERNEL_SCRATCH doubles in all
        threads = max(1, min(torch.get_num_threads(), KERNEL_SCRATCH // max(V * (6 + C), 1)))
        if lib.fs_composite_backward(nbx, n_blocks // nbx, B, C, n_geom, V, _ptr(means2d), _ptr(conics),
                                     _ptr(opacities), _ptr(feats), _ptr(gauss), _ptr(start), _ptr(background),
                                     s.alpha_min, s.alpha_max, _ptr(t_final), _ptr(end), _ptr(g_out),
                                     0 if g_final is None else _ptr(g_final), *(_ptr(g) for g in grads), threads):
            raise MemoryError("the compositing kernel's backward could not allocate its scratch memory")
        return (*grads, None, None, None, None, None, None, None, None)


COMPOSITE_SIGNATURES = (  # composite.c's functions, as ctypes declares them
    ("fs_composite_forward", (i64, i64, i64, i64, *[ptr] * 7, f64, f64, f64, ptr, ptr, ptr, c_int), c_int),
    ("fs_composite_backward", (i64, i64, i64, i64, i64, i64, *[ptr] * 7, f64, f64, *[ptr] * 8, c_int), c_int),
    ("fs_bin", (i64, i64, i64, *[ptr] * 5), c_int),
)


def composite_kernel():
    """composite.c, loaded (built on first use), or None where no compiler builds it."""
    return kernels.load("composite", COMPOSITE_SIGNATURES)


def _composite_kernel(settings: RasterSettings, features: torch.Tensor):
    """The compiled kernel when `settings.kernel` asks for it and the features are on the CPU, else None."""
    return kernels.pick(settings.kernel, features.device.type == "cpu", "composite", COMPOSITE_SIGNATURES,
                        "backend.kernel")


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
    lib = _composite_kernel(settings, features)
    with record_function("fs/bin"):
        bins = bin_gaussians(proj, W, H, B, lib)
    dev, dt = features.device, features.dtype
    if lib is not None:
        with record_function("fs/composite"):
            out, t_final = _KernelComposite.apply(
                *(t.double().contiguous() for t in (proj.means2d, proj.conics, proj.opacities, features)),
                bins.gaussian, bins.start, background.double().contiguous(), bins.nbx, B, n_geom, settings, lib)
            out, t_final = out.to(dt), t_final.to(dt)
        return _to_image(out, t_final, bins, B, W, H)
    basis = _pixel_basis(B, dt, dev)
    with record_function("fs/live_terms"):
        terms = _live_terms(proj, bins, basis, settings)
    with record_function("fs/composite"):
        g, blk = bins.gaussian.index_select(0, terms.rows), bins.block.index_select(0, terms.rows)
        coefs = _exponent_coefs(proj.means2d, proj.conics, proj.opacities, g, blk, bins.nbx, B)
        out, t_final = _Composite.apply(coefs, features, g, blk, terms.live, terms.trans, terms.t_final, basis,
                                        n_geom, background, settings.alpha_max)
    return _to_image(out, t_final, bins, B, W, H)


def _to_image(out, t_final, bins: Binning, B: int, W: int, H: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(C, P, n_blocks) features, (P, n_blocks) t_final -> (H, W, C) image, (H, W) alpha, cropping the blocks'
    overhang past the image edge."""
    n_ch = out.shape[0]
    img = out.reshape(n_ch, B, B, bins.nby, bins.nbx).permute(3, 1, 4, 2, 0).reshape(bins.nby * B, bins.nbx * B, n_ch)
    alpha = 1 - t_final.reshape(B, B, bins.nby, bins.nbx).permute(2, 0, 3, 1).reshape(bins.nby * B, bins.nbx * B)
    return img[:H, :W], alpha[:H, :W]
