"""Trained Gaussians -> the `Field` the shared exporter samples: points (M, 3) -> density, fruit_prob, rgb.

density(x) = Σᵢ σᵢ·exp(−½ dᵀΣᵢ⁻¹d), d = x − μᵢ, with the peak σᵢ chosen so that a ray crossing Gaussian i
along its thinnest axis gathers its opacity: σᵢ·√(2π)·sᵢ,min = −ln(1 − oᵢ). That makes σ a density in
1 / length like the NeRF's, so one export threshold serves both. fruit_prob and rgb are the same weights
applied to each Gaussian's sigmoid(fruit logit) and colour, divided by the density (DESIGN §8).

Gaussians are found through a uniform grid of cells: each is listed in the cells its cutoff box meets,
and a point meets only the Gaussians of its cell. The few Gaussians whose box spans many cells are
evaluated against every point instead. Each point's value depends on that point alone, so any chunking
gives the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fruitsplat.backends.splat.rasterize import covariances
from fruitsplat.capture import ROI


@dataclass
class FieldSettings:
    cutoff: float = 3.0  # standard deviations beyond which a Gaussian contributes nothing
    alpha_min: float = 1.0 / 255.0  # ... nor where o·exp(−½d²) is below this (the rasterizer's limit)
    alpha_max: float = 0.99
    chunk_pairs: int = 4_000_000  # (point, Gaussian) pairs evaluated at once: bounds memory
    big_cells: int = 64  # a Gaussian meeting more cells than this is evaluated against every point


class SplatField:
    """The Gaussians' density, fruit probability and colour at arbitrary points of the model frame."""

    def __init__(self, means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                 fruit_prob: torch.Tensor, rgb: torch.Tensor, bounds: ROI, settings: FieldSettings,
                 dilation: float = 0.0):
        """means (N, 3), quats (N, 4), scales (N, 3), opacities (N,), fruit_prob (N,), rgb (N, 3); all detached.

        `dilation` (model units) is added to every standard deviation in quadrature: a low-pass so that a
        grid of that spacing cannot step over Gaussians thinner than itself."""
        self.raw = (means, quats, scales, opacities, fruit_prob, rgb)
        self._bounds, self.settings, self.dilation = bounds, settings, dilation
        s = settings
        cov = covariances(quats, scales) + dilation**2 * torch.eye(3, dtype=means.dtype, device=means.device)
        thin = torch.linalg.eigvalsh(cov)[:, 0].clamp_min(1e-20).sqrt()
        o = opacities.clamp(max=s.alpha_max)
        peak = -torch.log1p(-o) / (math.sqrt(2 * math.pi) * thin)
        # this Gaussian matters where both d² <= cutoff² and o·exp(−½d²) >= alpha_min
        d2max = torch.minimum(torch.full_like(o, s.cutoff**2), 2 * torch.log((o / s.alpha_min).clamp_min(1.0)))
        half = torch.sqrt(d2max[:, None] * torch.diagonal(cov, dim1=1, dim2=2))  # (N, 3) box half-widths
        lo_b, hi_b = (torch.tensor(v, dtype=means.dtype, device=means.device) for v in (bounds.lo, bounds.hi))
        meets = (d2max > 0) & torch.all((means + half > lo_b) & (means - half < hi_b), 1)
        keep = torch.nonzero(meets).squeeze(1)
        self.means, self.precision = means[keep], torch.linalg.inv(cov[keep])
        self.peak, self.d2max = peak[keep], d2max[keep]
        self.fruit, self.rgb = fruit_prob[keep], rgb[keep]
        half = half[keep]
        self._build_cells(half, lo_b, hi_b)

    def _build_cells(self, half: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> None:
        dev = self.means.device
        n = len(self.means)
        self.lo = lo
        if n == 0:
            self.cell, self.dims = 1.0, (1, 1, 1)
            self.keys = torch.zeros(0, dtype=torch.long, device=dev)
            self.members = self.big = torch.zeros(0, dtype=torch.long, device=dev)
            return
        # cells about as large as a typical Gaussian's box: most Gaussians then meet a handful of cells
        self.cell = float(torch.quantile(2 * half.max(1).values.float(), 0.5).clamp_min(1e-6))
        dims = torch.clamp(torch.ceil((hi - lo) / self.cell).long(), min=1)
        self.dims = tuple(int(d) for d in dims)
        c0 = torch.floor((self.means - half - lo) / self.cell).long().clamp_min(0)
        c1 = torch.minimum(torch.floor((self.means + half - lo) / self.cell).long(), dims - 1)
        span = (c1 - c0 + 1).clamp_min(0)
        n_cells = span.prod(1)
        big = n_cells > self.settings.big_cells
        self.big = torch.nonzero(big).squeeze(1)
        small = torch.nonzero(~big & (n_cells > 0)).squeeze(1)
        counts = n_cells[small]
        g = torch.repeat_interleave(small, counts)
        k = torch.arange(len(g), device=dev) - (torch.cumsum(counts, 0) - counts).repeat_interleave(counts)
        sx, sy = span[g, 0], span[g, 1]
        ix = c0[g, 0] + k % sx
        iy = c0[g, 1] + (k // sx) % sy
        iz = c0[g, 2] + k // (sx * sy)
        keys = (ix * self.dims[1] + iy) * self.dims[2] + iz
        self.keys, order = torch.sort(keys)
        self.members = g[order]

    def bounds(self) -> ROI:
        return self._bounds

    def prefiltered(self, spacing: float) -> "SplatField":
        """The field to sample on a grid of `spacing` (model units): every Gaussian widened by spacing / 2."""
        return SplatField(*self.raw, self._bounds, self.settings, dilation=math.hypot(self.dilation, spacing / 2))

    def _cell_ranges(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For points (M, 3): where their cell's Gaussians start in `members`, and how many there are, (M,) each."""
        c = torch.floor((points - self.lo) / self.cell).long()
        inside = torch.all((c >= 0) & (c < torch.tensor(self.dims, device=points.device)), 1)
        key = (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]
        start = torch.searchsorted(self.keys, key)
        counts = torch.searchsorted(self.keys, key, right=True) - start
        return start, torch.where(inside, counts, torch.zeros_like(counts))

    @torch.no_grad()
    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (M, 3) -> density (M,) in 1 / model units, fruit_prob (M,), rgb (M, 3)."""
        pts = points.to(self.means)
        m = len(pts)
        density = torch.zeros(m, dtype=pts.dtype, device=pts.device)
        fruit = torch.zeros_like(density)
        rgb = torch.zeros(m, 3, dtype=pts.dtype, device=pts.device)
        if len(self.means):
            start, counts = self._cell_ranges(pts)
            load = torch.cumsum(counts + len(self.big), 0)
            # consecutive runs of points whose pairs fit in chunk_pairs (a run has at least one point)
            s = 0
            while s < m:
                base = int(load[s - 1]) if s > 0 else 0
                e = max(s + 1, int(torch.searchsorted(load, base + self.settings.chunk_pairs, right=True)))
                e = min(e, m)
                self._accumulate(pts[s:e], start[s:e], counts[s:e], density[s:e], fruit[s:e], rgb[s:e])
                s = e
        safe = density.clamp_min(1e-30)
        has = density > 0
        fruit = torch.where(has, fruit / safe, torch.zeros_like(fruit))
        rgb = torch.where(has[:, None], rgb / safe[:, None], torch.zeros_like(rgb))
        return density, fruit.clamp(0, 1), rgb.clamp(0, 1)

    def _accumulate(self, pts, start, counts, density, fruit, rgb) -> None:
        dev = pts.device
        p = torch.repeat_interleave(torch.arange(len(pts), device=dev), counts)
        k = torch.arange(len(p), device=dev) - (torch.cumsum(counts, 0) - counts).repeat_interleave(counts)
        g = self.members[start.repeat_interleave(counts) + k]
        if len(self.big):
            p = torch.cat([p, torch.arange(len(pts), device=dev).repeat_interleave(len(self.big))])
            g = torch.cat([g, self.big.repeat(len(pts))])
        if len(p) == 0:
            return
        d = pts.index_select(0, p) - self.means.index_select(0, g)
        prec = self.precision.index_select(0, g)
        m2 = (d.unsqueeze(-1) * prec).sum(-2).mul(d).sum(-1)  # dᵀ P d
        w = self.peak.index_select(0, g) * torch.exp(-0.5 * m2)
        w = torch.where(m2 <= self.d2max.index_select(0, g), w, torch.zeros_like(w))
        density.index_add_(0, p, w)
        fruit.index_add_(0, p, w * self.fruit.index_select(0, g))
        rgb.index_add_(0, p, w[:, None] * self.rgb.index_select(0, g))
