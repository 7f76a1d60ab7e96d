"""Trained Gaussians -> the `Field` the shared exporter samples: points (M, 3) -> density, fruit_prob, rgb.

density(x) = Σᵢ σᵢ·exp(−½ dᵀΣᵢ⁻¹d), d = x − μᵢ, with the peak σᵢ chosen so that a ray crossing Gaussian i
along its thinnest axis gathers its opacity: σᵢ·√(2π)·sᵢ,min = −ln(1 − oᵢ). That makes σ a density in
1 / length like the NeRF's, so one export threshold serves both. fruit_prob and rgb are the same weights
applied to each Gaussian's sigmoid(fruit logit) and colour, divided by the density.

Gaussians are found through a hierarchy of uniform grids (cells `level_factor`× larger per level): each Gaussian
is listed in the cells its cutoff box meets on the finest level where that is at most `max_cells`
cells, and a point meets only the Gaussians of its own cell on each level. Each point's value depends
on that point alone, so any chunking gives the same result. On CPU tensors the query and the support test run in a
compiled kernel (kernels/field.c) where a C compiler builds it: each point walks its cells' Gaussians in one pass,
with no (point, Gaussian) pair list; the pure-torch path below is the reference it is tested against.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from fruitsplat.backends import kernels
from fruitsplat.backends.base import Field
from fruitsplat.backends.kernels import c_int, i64, ptr
from fruitsplat.backends.splat.rasterize import covariances
from fruitsplat.capture import ROI


@dataclass
class FieldSettings:
    """How the field query finds and weighs a point's Gaussians: constants, not config, since the lookup grids
    change only how fast a query runs, never its values (tests/test_review_holes.py); `kernel` is backend.kernel."""

    cutoff: float = 3.0  # standard deviations beyond which a Gaussian contributes nothing
    alpha_min: float = 1.0 / 255.0  # ... nor where o·exp(−½d²) is below this (the rasterizer's limit)
    alpha_max: float = 0.99
    chunk_pairs: int = 4_000_000  # (point, Gaussian) pairs evaluated at once: bounds memory
    max_cells: int = 512  # a Gaussian is listed on the finest grid level where its box meets at most this many cells
    level_factor: int = 3  # cell size ratio between grid levels
    cell_scale: float = 0.25  # finest cell edge / the median Gaussian box width
    kernel: str = "auto"  # "auto": kernels/field.c on CPU where it builds, "torch": the pure-torch path, "c": the kernel


FIELD_SIGNATURES = (  # field.c's functions, as ctypes declares them
    ("fs_field_query", (i64, ptr, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, c_int), None),
    ("fs_field_support", (i64, ptr, i64, ptr, ptr, ptr, ptr, ptr, ptr, c_int), None),
)


class SplatField(Field):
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
        self.means, self.fruit, self.half = means[keep], fruit_prob[keep], half[keep]
        prec = torch.linalg.inv(cov[keep])
        iu = torch.triu_indices(3, 3, device=means.device)
        # what a (point, Gaussian) pair reads, packed so one gather serves each pass of _accumulate:
        # the geometry [μ (3), upper-triangle precision (6) with off-diagonals doubled, d²max], then
        # the values [peak σ, fruit, rgb (3)] only for pairs inside the cutoff
        upper = prec[:, iu[0], iu[1]] * torch.where(iu[0] == iu[1], 1.0, 2.0).to(prec)
        self._geom = torch.cat([self.means, upper, d2max[keep, None]], 1)  # (G, 10)
        self._values = torch.cat([peak[keep, None], self.fruit[:, None], rgb[keep]], 1)  # (G, 5)
        self.lo, self.hi = lo_b, hi_b
        self.levels = self._build_levels(torch.ones(len(keep), dtype=torch.bool, device=means.device))
        self._support: dict[float, list[_Level]] = {}
        self._packs: dict = {}  # the level lists packed for the kernel, by use

    def _build_levels(self, chosen: torch.Tensor) -> list["_Level"]:
        """The grid hierarchy over the bounds, listing the Gaussians where `chosen` (N,) is True."""
        lo, hi = self.lo, self.hi
        levels: list[_Level] = []
        todo = torch.nonzero(chosen).squeeze(1)
        if len(todo) == 0:
            return levels
        half = self.half
        # finest cells a fraction of a typical Gaussian's box: most Gaussians then meet a handful of cells
        cell = self.settings.cell_scale * float(torch.quantile(2 * half.max(1).values.float(), 0.5).clamp_min(1e-6))
        while len(todo):
            dims = torch.clamp(torch.ceil((hi - lo) / cell).long(), min=1)
            c0 = torch.floor((self.means[todo] - half[todo] - lo) / cell).long().clamp_min(0)
            c1 = torch.minimum(torch.floor((self.means[todo] + half[todo] - lo) / cell).long(), dims - 1)
            span = (c1 - c0 + 1).clamp_min(0)
            here = (span.prod(1) <= self.settings.max_cells) | bool(torch.all(dims == 1))
            levels.append(_Level.build(cell, dims, todo[here], c0[here], span[here]))
            todo = todo[~here]
            cell *= self.settings.level_factor
        return levels

    def fruit_support(self, points: torch.Tensor, threshold: float, min_density: float = 0.0) -> torch.Tensor:
        """(M,) bool: where fruit_prob can reach `threshold` at all. fruit_prob is a weighted mean of the
        Gaussians' probabilities, so it needs a Gaussian with probability >= threshold nearby; the
        exporter samples only these points. (min_density is not used: the density needs the full query.)"""
        if threshold not in self._support:
            self._support[threshold] = self._build_levels(self.fruit >= threshold)
        pts = points.to(self.means)
        lib = self._lib()
        if lib is not None:
            packed = self._packed(("support", threshold), self._support[threshold])
            pts64 = pts.double().contiguous()  # bound to a name: ctypes reads its memory after this line
            near = torch.empty(len(pts), dtype=torch.uint8)
            lib.fs_field_support(len(pts), pts64.data_ptr(), len(packed.cell), packed.cell.data_ptr(),
                                 packed.dims.data_ptr(), packed.offset.data_ptr(), packed.keys.data_ptr(),
                                 self._lo64.data_ptr(), near.data_ptr(), torch.get_num_threads())
            return near.bool()
        near = torch.zeros(len(pts), dtype=torch.bool, device=pts.device)
        for level in self._support[threshold]:
            near |= level.ranges(pts, self.lo)[1] > 0
        return near

    def support_boxes(self, threshold: float, min_density: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi), (K, 3) each, model frame: fruit_prob < threshold outside these boxes, the boxes of the
        Gaussians whose own probability reaches it (the exporter walks only the grid bricks they meet)."""
        fruit = self.fruit >= threshold
        return self.means[fruit] - self.half[fruit], self.means[fruit] + self.half[fruit]

    def _lib(self):
        return kernels.pick(self.settings.kernel, self.means.device.type == "cpu", "field", FIELD_SIGNATURES,
                            "backend.kernel")

    def _packed(self, name, levels: list["_Level"]) -> "_PackedLevels":
        """`levels` as the kernel reads them, built once per level list."""
        if name not in self._packs:
            self._packs[name] = _PackedLevels.of(levels)
        return self._packs[name]

    @functools.cached_property
    def _lo64(self) -> torch.Tensor:
        return self.lo.double().contiguous()

    @functools.cached_property
    def _gaussians64(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The packed geometry (G, 10) and values (G, 5) in float64, as the kernel reads them."""
        return self._geom.double().contiguous(), self._values.double().contiguous()

    def prefiltered(self, spacing: float) -> "SplatField":
        """The field to sample on a grid of `spacing` (model units): every Gaussian widened by spacing / 2."""
        return SplatField(*self.raw, self._bounds, self.settings, dilation=math.hypot(self.dilation, spacing / 2))

    @torch.no_grad()
    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (M, 3) -> density (M,) in 1 / model units, fruit_prob (M,), rgb (M, 3)."""
        pts = points.to(self.means)
        m = len(pts)
        lib = self._lib()
        if lib is not None and self.levels:
            packed = self._packed("query", self.levels)
            geom64, values64 = self._gaussians64
            pts64 = pts.double().contiguous()  # bound to a name: ctypes reads its memory after this line
            acc64 = torch.empty(m, 5, dtype=torch.float64)  # Σw, Σw·fruit, Σw·rgb
            lib.fs_field_query(m, pts64.data_ptr(), len(packed.cell), packed.cell.data_ptr(), packed.dims.data_ptr(),
                               packed.offset.data_ptr(), packed.keys.data_ptr(), packed.members.data_ptr(),
                               self._lo64.data_ptr(), geom64.data_ptr(), values64.data_ptr(), acc64.data_ptr(),
                               torch.get_num_threads())
            acc = acc64.to(pts.dtype)
        else:
            acc = self._sums_by_pairs(pts)
        density, fruit, rgb = acc[:, 0], acc[:, 1], acc[:, 2:]
        safe = density.clamp_min(1e-30)
        has = density > 0
        fruit = torch.where(has, fruit / safe, torch.zeros_like(fruit))
        rgb = torch.where(has[:, None], rgb / safe[:, None], torch.zeros_like(rgb))
        return density, fruit.clamp(0, 1), rgb.clamp(0, 1)

    def _sums_by_pairs(self, pts: torch.Tensor) -> torch.Tensor:
        """The pure-torch path: points (M, 3) -> (M, 5) Σw, Σw·fruit, Σw·rgb, from (point, Gaussian) pair lists."""
        m = len(pts)
        acc = torch.zeros(m, 5, dtype=pts.dtype, device=pts.device)
        if not self.levels:
            return acc
        ranges = [level.ranges(pts, self.lo) for level in self.levels]  # (start, count) per level, (M,) each
        load = torch.cumsum(sum(c for _, c in ranges), 0)
        # consecutive runs of points whose pairs fit in chunk_pairs (a run has at least one point)
        s = 0
        while s < m:
            base = int(load[s - 1]) if s > 0 else 0
            e = min(m, max(s + 1, int(torch.searchsorted(load, base + self.settings.chunk_pairs, right=True))))
            pairs = [level.pairs(start[s:e], count[s:e]) for level, (start, count) in zip(self.levels, ranges)]
            p, g = torch.cat([p for p, _ in pairs]), torch.cat([g for _, g in pairs])
            self._accumulate(pts[s:e], p, g, acc[s:e])
            s = e
        return acc

    def _accumulate(self, pts, p, g, acc) -> None:
        """Add the contributions of the (point, Gaussian) pairs p, g (Q,) to acc (M, 5) of pts."""
        if len(p) == 0:
            return
        geom = self._geom.index_select(0, g)  # (Q, 10)
        dx, dy, dz = (pts.index_select(0, p) - geom[:, :3]).unbind(1)
        c = geom[:, 3:9].unbind(1)  # packed upper triangle: xx, 2xy, 2xz, yy, 2yz, zz
        m2 = dx * (c[0] * dx + c[1] * dy + c[2] * dz) + dy * (c[3] * dy + c[4] * dz) + c[5] * dz * dz  # dᵀ P d
        inside = torch.nonzero(m2 <= geom[:, 9]).squeeze(1)
        p, g, m2 = p[inside], g[inside], m2[inside]
        values = self._values.index_select(0, g)  # (Q', 5)
        w = values[:, 0] * torch.exp(-0.5 * m2)
        acc.index_add_(0, p, torch.cat([w[:, None], w[:, None] * values[:, 1:]], 1))


@dataclass
class _Level:
    """One grid of the hierarchy: the Gaussians listed in each cell, as (cell key, Gaussian) pairs sorted by key."""

    cell: float
    dims: tuple[int, int, int]
    keys: torch.Tensor  # (K,) long, sorted
    members: torch.Tensor  # (K,) long, Gaussian index of each key

    @staticmethod
    def build(cell: float, dims: torch.Tensor, ids: torch.Tensor, c0: torch.Tensor, span: torch.Tensor) -> "_Level":
        """Gaussians `ids` (G,) whose boxes cover cells c0 .. c0 + span - 1, (G, 3) each."""
        counts = span.prod(1)
        rep = torch.repeat_interleave(torch.arange(len(ids), device=ids.device), counts)
        k = torch.arange(len(rep), device=ids.device) - (torch.cumsum(counts, 0) - counts).index_select(0, rep)
        sx, sy = span[rep, 0], span[rep, 1]
        ix, iy, iz = c0[rep, 0] + k % sx, c0[rep, 1] + (k // sx) % sy, c0[rep, 2] + k // (sx * sy)
        d = tuple(int(x) for x in dims)
        keys, order = torch.sort((ix * d[1] + iy) * d[2] + iz)
        return _Level(cell, d, keys, ids.index_select(0, rep.index_select(0, order)))

    def ranges(self, points: torch.Tensor, lo: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For points (M, 3): where their cell's Gaussians start in `members`, and how many there are, (M,) each."""
        c = torch.floor((points - lo) / self.cell).long()
        inside = torch.all((c >= 0) & (c < torch.tensor(self.dims, device=points.device)), 1)
        key = (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]
        start = torch.searchsorted(self.keys, key)
        counts = torch.searchsorted(self.keys, key, right=True) - start
        return start, torch.where(inside, counts, torch.zeros_like(counts))

    def pairs(self, start: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(point, Gaussian) index pairs (Q,) each, for points with these ranges (point indices local to the run)."""
        p = torch.repeat_interleave(torch.arange(len(start), device=start.device), counts)
        k = torch.arange(len(p), device=start.device) - (torch.cumsum(counts, 0) - counts).index_select(0, p)
        return p, self.members.index_select(0, start.index_select(0, p) + k)


@dataclass
class _PackedLevels:
    """A list of levels concatenated for kernels/field.c: level l's keys and members are [offset[l], offset[l+1])."""

    cell: torch.Tensor  # (L,) float64
    dims: torch.Tensor  # (L, 3) int64
    offset: torch.Tensor  # (L + 1,) int64
    keys: torch.Tensor  # (K,) int64, sorted within each level
    members: torch.Tensor  # (K,) int64

    @staticmethod
    def of(levels: list[_Level]) -> "_PackedLevels":
        sizes = torch.tensor([0] + [len(level.keys) for level in levels], dtype=torch.int64)
        def cat(parts):
            return torch.cat(parts).cpu().long().contiguous() if parts else torch.zeros(0, dtype=torch.int64)

        return _PackedLevels(torch.tensor([level.cell for level in levels], dtype=torch.float64),
                             torch.tensor([level.dims for level in levels], dtype=torch.int64).reshape(-1, 3),
                             torch.cumsum(sizes, 0), cat([level.keys for level in levels]),
                             cat([level.members for level in levels]))
