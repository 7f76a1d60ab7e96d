"""The semantic radiance field: points (M, 3) in the model frame -> density, colour, fruit logit; and volume rendering.

DVGO-style: a dense density grid; colour = sigmoid(base colour grid + a view-dependent MLP on a
feature grid); a fruit head on its own grid plus the *detached* colour features, so the fruit loss can never
move geometry or colour. Fruit logits are composited with detached weights.

Speed comes from shading few samples: cells the occupancy grid marks empty are skipped, a gradient-free
pre-pass drops samples behind opaque surfaces (transmittance below `min_transmittance`), and the MLP heads
run only where a sample's weight matters. The cheap base colour grid is evaluated everywhere, so the
transparent start (every weight tiny) still trains colour and geometry.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import nn

from fruitsplat.backends.base import Field
from fruitsplat.backends.nerf.config import NerfConfig
from fruitsplat.backends.nerf.grid import DenseGrid
from fruitsplat.cloud import Fill

# relative slack on a cell's density bound: float32 rounding in the lookups is orders of magnitude smaller, and a
# cell kept by the slack alone costs only its queries
BOUND_SLACK = 1e-3
# the heads are small: colour is mostly the grid's, the fruit head separates fruit from leaf by colour and place
COLOR_CHANNELS = 12  # view-dependent feature grid channels (view_dependent only)
COLOR_HIDDEN = 64  # colour MLP width (view_dependent only)
FRUIT_CHANNELS = 4  # fruit feature grid channels
FRUIT_HIDDEN = 32  # fruit MLP width
OUTER_FAR = 200.0  # the farthest outer sample, in model units (ROI half-extents): far enough for the horizon
BACKGROUND_LOGIT = -8.0  # the fruit logit of what lies beyond every sample: the world outside is never fruit


def sample_offsets(rays: int, k: int, randomise: bool, generator: torch.Generator | None,
                   device: torch.device) -> torch.Tensor:
    """(rays, k) positions of the samples within their strata: random, or the strata's middles. Random ones are
    drawn on the generator's own device (the fit loop's is on the CPU), so a seeded fit repeats on any device."""
    if not randomise:
        return torch.full((rays, k), 0.5, device=device)
    return torch.rand(rays, k, generator=generator, device=generator.device if generator else device).to(device)


class NerfField(nn.Module, Field):
    # no ray ever reaches the inside of an opaque fruit to lower its density, so the export keeps the inside:
    # on apple and plum the median distance of a fruit's points from their centre is 0.81 r (a ball: 0.79 r)
    fill = Fill.solid

    def __init__(self, cfg: NerfConfig, box_lo: torch.Tensor, box_hi: torch.Tensor):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("box_lo", box_lo.float())
        self.register_buffer("box_hi", box_hi.float())
        self._support: tuple[tuple | None, torch.Tensor | None] = (None, None)  # (density version and bar, cells)
        # Density is parameterised per grid cell (σ = softplus(raw + shift) / cell): a raw value of a few
        # units already makes a cell opaque, so Adam's bounded steps reach solid surfaces in tens of
        # steps instead of hundreds. The shift makes the initial alpha of one sample step init_alpha.
        self.sample_step = float((box_hi - box_lo).norm()) / cfg.samples_per_ray  # the training samples' spacing
        self.cell = float((box_hi - box_lo).max()) / cfg.density_res
        sigma0 = -math.log(1 - cfg.init_alpha) / self.sample_step
        self.density_shift = math.log(math.expm1(sigma0 * self.cell))
        self.density = DenseGrid(cfg.density_res, 1, kernel=cfg.kernel.value)
        self.base_rgb = DenseGrid(cfg.color_res, 3, kernel=cfg.kernel.value)  # colour logits, view-independent
        # optional view-dependent residual: a feature grid + MLP (off on CPU: the MLP dominates a step's cost
        # and diffuse scenes such as trees gain little from it)
        self.feat_channels = COLOR_CHANNELS if cfg.view_dependent else 0
        if cfg.view_dependent:
            self.color = DenseGrid(cfg.color_res, COLOR_CHANNELS, kernel=cfg.kernel.value)
            self.color_mlp = nn.Sequential(nn.Linear(COLOR_CHANNELS + 3, COLOR_HIDDEN), nn.ReLU(),
                                           nn.Linear(COLOR_HIDDEN, COLOR_HIDDEN), nn.ReLU(), nn.Linear(COLOR_HIDDEN, 3))
        self.fruit = DenseGrid(cfg.fruit_res, FRUIT_CHANNELS, kernel=cfg.kernel.value)
        self.fruit_mlp = nn.Sequential(nn.Linear(FRUIT_CHANNELS + 3 + self.feat_channels, FRUIT_HIDDEN), nn.ReLU(),
                                       nn.Linear(FRUIT_HIDDEN, 1))
        # The world outside the box (ground, neighbouring trees) lives on coarse grids over a contracted
        # space: box coordinates x in [-1, 1]³ stay, farther points map into the shell 1 < |c|∞ < 2
        # (c = (2 - 1/|x|∞) x/|x|∞), so the whole ground fits in outer_res³ cells. Its density is per
        # contracted length, so every outer cell starts equally transparent.
        self.outer_cell = 4.0 / cfg.outer_res if cfg.outer_res else 0.0
        if cfg.outer_res:
            self.outer_density = DenseGrid(cfg.outer_res, 1, kernel=cfg.kernel.value)
            self.outer_rgb = DenseGrid(cfg.outer_res, 3, kernel=cfg.kernel.value)
            self.outer_shift = math.log(math.expm1(-math.log(1 - cfg.init_alpha)))
        # What is left (the sky) is a colour per view direction. A small MLP: with enough capacity it could
        # paint a blurred tree onto the sky from 100 viewpoints instead of growing density.
        self.background = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 3))
        with torch.no_grad():
            self.fruit.table.normal_(0, 0.1)  # symmetric start: zero features would give the fruit MLP no gradient
        if cfg.view_dependent:
            with torch.no_grad():
                self.color.table.normal_(0, 0.1)
                # the view-dependent residual starts at zero: at first colour is the base grid alone
                self.color_mlp[-1].weight.zero_()
                self.color_mlp[-1].bias.zero_()

    @torch.no_grad()
    def seed_density(self, points: torch.Tensor, alpha: float, dilate: int, grow_below: float = 0.0) -> int:
        """Start the density grid solid near points (P, 3) in the model frame: vertices within `dilate` cells of
        a point get `alpha` per sample step. A sharp start where matter surely is, so training carves detail
        instead of condensing fog. With `grow_below` > 0 only the connected parts of the points' vertices with
        fewer than that many vertices are grown by `dilate`; larger ones start as they are. Returns the number
        of seeded vertices."""
        r = self.cfg.density_res
        x = self.normalise(points.to(self.box_lo))
        x = x[(x.abs() <= 1).all(-1)]
        if len(x) == 0:
            return 0
        v = ((x + 1) * 0.5 * (r - 1)).round().long()
        hit = torch.zeros(r, r, r, device=x.device)
        hit[v[:, 0], v[:, 1], v[:, 2]] = 1
        if dilate > 0:
            grow = hit if grow_below <= 0 else small_parts(hit > 0, grow_below).to(hit)
            hit = torch.maximum(hit, F.max_pool3d(grow[None, None], 2 * dilate + 1, stride=1, padding=dilate)[0, 0])
        self.density.table[hit.reshape(-1) > 0, 0] = self.raw_density(alpha)
        return int(hit.sum())

    @torch.no_grad()
    def condense_fog(self, keep_alpha: float, empty_alpha: float) -> int:
        """Set every density vertex whose alpha per sample step is below `keep_alpha` to `empty_alpha`; returns the
        number of vertices kept."""
        raw = self.density.table[:, 0]
        alpha = -torch.expm1(-self.sigma_of_raw(raw) * self.sample_step)
        fog = alpha < keep_alpha
        raw[fog] = self.raw_density(empty_alpha)
        return int((~fog).sum())

    def sigma_of_raw(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw density grid values (any shape) -> density per model-frame length unit."""
        return F.softplus(raw + self.density_shift) / self.cell

    def raw_density(self, alpha: float) -> float:
        """The density grid's raw value at which one training sample step has this alpha (sigma_of_raw's inverse)."""
        return math.log(math.expm1(-math.log(1 - alpha) / self.sample_step * self.cell)) - self.density_shift

    # --- point queries -------------------------------------------------------------------------
    def normalise(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.box_lo) / (self.box_hi - self.box_lo) * 2 - 1

    def contract(self, points: torch.Tensor) -> torch.Tensor:
        """Model-frame points (..., 3) -> contracted coordinates (..., 3) in [-2, 2]³, identity inside the box."""
        x = self.normalise(points)
        n = x.abs().amax(-1, keepdim=True).clamp_min(1e-9)
        return torch.where(n <= 1, x, (2 - 1 / n) * x / n)

    def inside(self, points: torch.Tensor) -> torch.Tensor:
        return ((points >= self.box_lo) & (points <= self.box_hi)).all(-1)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """x: normalised points (M, 3) -> density (M,) per model-frame length unit."""
        return self.sigma_of_raw(self.density(x)[:, 0])

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised points (M, 3) -> colour features (M, 3 [+ C]): base colour logits [+ feature grid]."""
        base = self.base_rgb(x)
        return torch.cat([base, self.color(x)], -1) if self.feat_channels else base

    def rgb_logits(self, features: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """Colour features (M, 3 [+ C]) and view directions (M, 3) -> colour logits (M, 3)."""
        if not self.feat_channels:
            return features
        return features[:, :3] + self.color_mlp(torch.cat([features[:, 3:], dirs], -1))

    def fruit_logit(self, x: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return self.fruit_mlp(torch.cat([self.fruit(x), features.detach()], -1))[:, 0]

    def _support_cells(self, min_density: float) -> torch.Tensor:
        """(D-1, D-1, D-1) bool over the density grid's cells (D = density_res): False only where no point of the
        cell reaches `min_density`. A lookup is a convex combination of its cell's eight vertices, so the densest
        vertex bounds the cell. Rebuilt when the density has changed."""
        key = (self.density.table._version, min_density)
        if self._support[0] != key:
            raw_max = F.max_pool3d(self.density.as_volume()[None], 2, stride=1)[0, 0]
            sigma_max = self.sigma_of_raw(raw_max)
            self._support = (key, sigma_max * (1 + BOUND_SLACK) >= min_density)
        return self._support[1]

    @torch.no_grad()
    def fruit_support(self, points: torch.Tensor, threshold: float, min_density: float = 0.0) -> torch.Tensor:
        """(M,) bool: points inside the box whose density reaches `min_density`; the exporter queries only these.
        Points in cells whose vertices all lie below it are rejected without a lookup. (fruit_prob comes from an
        MLP, whose bound over a cell is too loose to rule out more: `threshold` is not used.)"""
        pts = points.to(self.box_lo)
        x = self.normalise(pts)
        keep = self.inside(pts)
        keep &= self.occupied(self._support_cells(min_density), x)
        idx = keep.nonzero()[:, 0]
        if len(idx):
            keep[idx] = self.sigma(x[idx]) >= min_density
        return keep

    @torch.no_grad()
    def support_boxes(self, threshold: float, min_density: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi), (K, 3) each, model frame: the density grid's cells that may reach `min_density`; nothing
        outside them does."""
        cells = self._support_cells(min_density)
        size = (self.box_hi - self.box_lo) / cells.shape[0]
        lo = self.box_lo + torch.nonzero(cells).to(size) * size
        return lo, lo + size

    @torch.no_grad()
    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Field protocol: points (M, 3) model frame -> density (M,), fruit_prob (M,), rgb (M, 3), in chunks."""
        dens, prob, rgb = [], [], []
        view = torch.tensor([0.0, 0.0, -1.0], device=points.device)  # colour as seen from above
        for chunk in points.split(self.cfg.chunk_points):
            chunk = chunk.to(self.box_lo.device).float()
            x = self.normalise(chunk)
            inside = self.inside(chunk).float()
            feat = self.features(x)
            dens.append(self.sigma(x) * inside)
            prob.append(torch.sigmoid(self.fruit_logit(x, feat)) * inside)
            rgb.append(torch.sigmoid(self.rgb_logits(feat, view.expand(len(chunk), 3))))
        return torch.cat(dens), torch.cat(prob), torch.cat(rgb)

    # --- rays ----------------------------------------------------------------------------------
    def ray_box(self, origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Entry and exit distances of rays (R, 3) through the box; exit <= entry where they miss."""
        inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
        t0 = (self.box_lo - origins) * inv
        t1 = (self.box_hi - origins) * inv
        near = torch.minimum(t0, t1).amax(-1).clamp_min(0)
        far = torch.maximum(t0, t1).amin(-1)
        return near, far

    def outer_samples(self, origins: torch.Tensor, dirs: torch.Tensor, far: torch.Tensor, hit: torch.Tensor,
                      randomise: bool, generator: torch.Generator | None) -> tuple[torch.Tensor, ...]:
        """cfg.outer_samples stratified samples per ray (R rays) beyond the box exit, or from the camera where
        the ray misses the box, out to OUTER_FAR. Spaced evenly in u = t (t < 1) and 2 - 1/t (t >= 1),
        t in box half-extents, i.e. linearly near the camera and in disparity far away, so the contracted
        space is sampled about evenly. -> contracted points (R, K, 3), contracted lengths (R, K), distances (R, K)."""
        k = self.cfg.outer_samples
        half = float((self.box_hi - self.box_lo).max()) / 2
        t0 = torch.where(hit, far, torch.zeros_like(far)) / half
        u0 = torch.where(t0 < 1, t0, 2 - 1 / t0.clamp_min(1))
        u1 = torch.full_like(u0, 2 - half / OUTER_FAR).maximum(u0 + 1e-6)
        edges = u0[:, None] + (u1 - u0)[:, None] * torch.linspace(0, 1, k + 1, device=origins.device)[None]
        offsets = sample_offsets(len(origins), k, randomise, generator, origins.device)
        u = edges[:, :-1] + (edges[:, 1:] - edges[:, :-1]) * offsets

        def to_t(v: torch.Tensor) -> torch.Tensor:
            return torch.where(v < 1, v, 1 / (2 - v).clamp_min(1e-6)) * half

        t, t_edges = to_t(u), to_t(edges)
        c = self.contract(origins[:, None] + dirs[:, None] * t[..., None])
        c_edges = self.contract(origins[:, None] + dirs[:, None] * t_edges[..., None])
        return c, (c_edges[:, 1:] - c_edges[:, :-1]).norm(dim=-1), t

    def render(self, origins: torch.Tensor, dirs: torch.Tensor, occupancy: torch.Tensor | None,
               randomise: bool, generator: torch.Generator | None = None,
               weight_threshold: float | None = None) -> dict[str, torch.Tensor]:
        """Volume rendering of R rays -> rgb (R, 3), fruit_logit (R,), fruit_prob (R,), depth (R,) (the median,
        _median_depth), alpha (R,), and the distortion loss terms. Samples in empty occupancy cells are skipped, and
        the colour and fruit heads run only where the weight exceeds `weight_threshold` (default
        cfg.weight_threshold).

        One function over 60 lines on purpose: the box's samples and the outer shell's composite along one ray, and
        a split would hand a dozen (R, N) tensors from part to part in an order the gradients depend on."""
        cfg = self.cfg
        n = cfg.samples_per_ray
        near, far = self.ray_box(origins, dirs)
        hit = far > near
        span = (far - near).clamp_min(0)
        offsets = sample_offsets(len(origins), n, randomise, generator, origins.device)
        frac = (torch.arange(n, device=origins.device)[None] + offsets) / n  # (R, N) in [0, 1)
        t = near[:, None] + span[:, None] * frac
        delta = (span / n)[:, None].expand(-1, n)
        pts = origins[:, None] + dirs[:, None] * t[..., None]  # (R, N, 3)
        x = self.normalise(pts)
        valid = hit[:, None] & (x.abs() <= 1).all(-1)
        if occupancy is not None:
            valid &= self.occupied(occupancy, x)
        if cfg.min_transmittance > 0:
            # gradient-free pre-pass: samples hidden behind opaque matter change nothing and are dropped
            with torch.no_grad():
                trans = self._transmittance(self._scatter(valid, self.sigma, x, t) * delta)
                valid &= trans > cfg.min_transmittance
        sigma = self._scatter(valid, self.sigma, x, t)
        optical = sigma * delta
        if cfg.outer_res:  # the outer samples lie behind the box's, so they composite after them
            c, delta_c, t_out = self.outer_samples(origins, dirs, far, hit, randomise, generator)
            g = (c / 2).reshape(-1, 3)
            optical_out = F.softplus(self.outer_density(g)[:, 0] + self.outer_shift).view_as(delta_c) \
                / self.outer_cell * delta_c
            optical = torch.cat([optical, optical_out], 1)
        weights = (1 - torch.exp(-optical)) * self._transmittance(optical)
        if cfg.outer_res:
            weights, weights_out = weights[:, :n], weights[:, n:]
        acc = weights.sum(1)  # opacity of the box alone
        threshold = cfg.weight_threshold if weight_threshold is None else weight_threshold
        # colour: the cheap base grid at every shaded sample, the MLP residual and fruit head where it matters
        base = valid.nonzero(as_tuple=True)
        rgb_pts = torch.zeros(*t.shape, 3, device=t.device)
        if len(base[0]):
            rgb_pts = rgb_pts.index_put(base, self.base_rgb(x[base]))
        busy = (weights > threshold).nonzero(as_tuple=True)
        logit_pts = torch.zeros_like(t)
        if len(busy[0]):
            feat = self.features(x[busy])
            if self.feat_channels:
                rgb_pts = rgb_pts.index_put(busy, self.color_mlp(torch.cat([feat[:, 3:], dirs[busy[0]]], -1)),
                                            accumulate=True)
            logit_pts = logit_pts.index_put(busy, self.fruit_logit(x[busy], feat))
        rgb_pts = torch.sigmoid(rgb_pts)
        background = torch.sigmoid(self.background(dirs))
        rgb = (weights[..., None] * rgb_pts).sum(1)
        acc_all, weights_all, t_all = acc, weights, t
        if cfg.outer_res:
            rgb_out = torch.sigmoid(self.outer_rgb(g)).view(*delta_c.shape, 3)
            rgb = rgb + (weights_out[..., None] * rgb_out).sum(1)
            acc_all = acc + weights_out.sum(1)
            weights_all, t_all = torch.cat([weights, weights_out], 1), torch.cat([t, t_out], 1)
        depth = self._median_depth(weights_all, t_all)
        rgb = rgb + (1 - acc_all)[:, None] * background
        w_d, acc_d = weights.detach(), acc.detach()
        # everything outside the box (outer shell and sky) is never fruit
        fruit_logit = (w_d * logit_pts).sum(1) + (1 - acc_d) * BACKGROUND_LOGIT
        fruit_prob = (w_d * torch.sigmoid(logit_pts)).sum(1)  # empty space renders "no fruit"
        # O(N) distortion loss (Mip-NeRF 360) on normalised ray positions
        mid = frac
        w_cum = torch.cumsum(weights, 1) - weights
        wm_cum = torch.cumsum(weights * mid, 1) - weights * mid
        distortion = (2 * weights * (mid * w_cum - wm_cum)).sum(1) + (weights**2).sum(1) / (3 * n)
        return {"rgb": rgb, "fruit_logit": fruit_logit, "fruit_prob": fruit_prob, "depth": depth, "alpha": acc,
                "distortion": distortion}

    @staticmethod
    @torch.no_grad()
    def _median_depth(weights: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(R, S) weights and distances of samples in ray order -> (R,) the distance where the ray has met half of
        its opacity (0 for a ray that meets none). The weighted mean is pulled toward the camera by the faint
        density in front of a surface: at the fruit blobs of the SfM photo lemon it read 0.90x the splat's depth,
        and the fruit radius measured from it 0.87x the truth (experiments/results/photos_sfm.md)."""
        cum = torch.cumsum(weights, 1)
        first = (cum < 0.5 * cum[:, -1:]).sum(1, keepdim=True).clamp_max(t.shape[1] - 1)
        return torch.where(cum[:, -1] > 0, t.gather(1, first)[:, 0], torch.zeros_like(t[:, 0]))

    @staticmethod
    def _scatter(mask: torch.Tensor, fn, x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """fn evaluated at x[mask], zeros elsewhere: (R, N)."""
        out = torch.zeros_like(like)
        idx = mask.nonzero(as_tuple=True)
        return out.index_put(idx, fn(x[idx])) if len(idx[0]) else out

    @staticmethod
    def _transmittance(optical_depth: torch.Tensor) -> torch.Tensor:
        """(R, N) per-sample σ·δ -> transmittance before each sample (R, N)."""
        before = torch.cumsum(optical_depth, 1) - optical_depth
        return torch.exp(-before)

    @staticmethod
    def occupied(occupancy: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Occupancy grid (R, R, R) looked up at normalised points (..., 3) -> (...) bool."""
        res = occupancy.shape[0]
        cell = ((x + 1) * 0.5 * res).long().clamp(0, res - 1)
        return occupancy[cell[..., 0], cell[..., 1], cell[..., 2]]

    @torch.no_grad()
    def occupancy_grid(self) -> torch.Tensor:
        """(R, R, R) bool: cells where one cell-long step through the densest point has alpha above
        cfg.occupancy_threshold, dilated one cell so surfaces can still grow outwards."""
        cfg = self.cfg
        sigma = self.sigma_of_raw(self.density.as_volume())  # (1, D, D, D)
        pooled = F.adaptive_max_pool3d(sigma[None], cfg.occupancy_res)[0, 0]
        occ = 1 - torch.exp(-pooled * self.cell) > cfg.occupancy_threshold
        return F.max_pool3d(occ[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0


def small_parts(hit: torch.Tensor, below: float) -> torch.Tensor:
    """(R, R, R) bool vertices -> the same, keeping only the 26-connected parts of fewer than `below` vertices."""
    labels, n = ndimage.label(hit.cpu().numpy(), structure=np.ones((3, 3, 3)))
    size = np.bincount(labels.ravel(), minlength=n + 1)
    keep = size < below
    keep[0] = False
    return torch.from_numpy(keep[labels]).to(hit.device)
