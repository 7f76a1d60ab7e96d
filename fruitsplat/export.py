"""Field + region of interest -> FruitCloud: the field sampled on a uniform grid, kept where dense and fruit.

One exporter serves every backend. The grid is walked in chunks of `chunk_points`, so peak memory is
set by config, not by the grid size. Points are sampled in the field's training frame and mapped back
to the input world frame with the capture's `to_input` similarity.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from enum import Enum

import numpy as np
import torch
from tqdm import tqdm

from fruitsplat.backends.base import Field
from fruitsplat.capture import ROI
from fruitsplat.cloud import FruitCloud
from fruitsplat.domains import at_least, fraction, knob, non_negative, positive
from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity

DIAGNOSTIC_POINTS = 200_000  # random grid points whose density distribution the stats report: stable quantiles


class DensityMode(str, Enum):
    radius = "radius"  # threshold on 1 - exp(-σ · r): the opacity of one fruit radius of this density
    alpha = "alpha"  # threshold on 1 - exp(-σ · voxel): the opacity of one voxel step
    raw = "raw"  # threshold on σ itself (FruitNeRF's σ ≥ 70; changes meaning with scene scale)


@dataclass
class ExportConfig:
    """conf/export/*.yaml. Lengths in the input world frame's units."""

    voxel_size: float = knob(0.0, non_negative("a length >= 0 (0: from the fruit radius)"))  # 0: radius / voxels_per_radius
    voxels_per_radius: float = knob(8.0, positive)
    density_mode: DensityMode = DensityMode.radius
    density_threshold: float = knob(0.5, non_negative)  # an opacity in (0, 1) for the radius and alpha modes
    # fruit_prob a point must reach: 0.7 was at least as good as FruitNeRF's 0.9 on every model measured
    # (experiments/results/recall.md)
    fruit_threshold: float = knob(0.7, fraction("a probability in [0, 1]"))
    chunk_points: int = knob(262144, at_least(1))  # grid points per field query: bounds peak memory
    # the grid is walked in bricks of this many voxels a side, skipping those the field's support boxes miss (0: every
    # point); 4 exported fastest of 16, 8 and 4 on every tree measured (experiments/results/export_support_splat_bricks.md)
    brick_voxels: int = knob(4, at_least(0)("an integer >= 0 (0: walk every point)"))
    # refuse to test more grid points than this (a voxel size far too small); only the walked bricks count
    max_grid_points: int = knob(1_000_000_000, at_least(1))
    progress: bool = True


@dataclass
class ExportStats:
    """What the thresholds did: the first thing to read when a count is 0."""

    grid_shape: tuple[int, int, int]
    n_grid: int
    n_dense: int  # passed the density threshold (among the evaluated points)
    n_kept: int  # passed both thresholds
    density_quantiles: dict  # of the thresholded density quantity (alpha or σ) over the grid
    fruit_quantiles_dense: dict  # of fruit_prob among dense points
    n_evaluated: int = -1  # grid points the field was queried at (the rest cannot be fruit; -1: all)
    n_walked: int = -1  # grid points in the bricks the field's support boxes meet (-1: all)


def grid_axes(roi: ROI, voxel: float) -> list[np.ndarray]:
    """Voxel-centre coordinates along x, y, z covering the ROI."""
    axes = []
    for lo, hi in zip(roi.lo, roi.hi):
        n = max(1, int(math.ceil((hi - lo) / voxel)))
        centre = (lo + hi) / 2
        axes.append(centre + (np.arange(n) - (n - 1) / 2) * voxel)
    return axes


def occupied_bricks(box_lo: torch.Tensor, box_hi: torch.Tensor, axes: list[np.ndarray], voxel: float,
                    brick: int) -> torch.Tensor:
    """(B, 3) long: the bricks (`brick` grid points a side, x slowest order) holding a grid point inside
    one of the boxes box_lo .. box_hi, (K, 3) each, in the grid's frame; `axes` are the grid's voxel
    centres (`grid_axes`), `voxel` apart."""
    shape = torch.tensor([len(a) for a in axes])
    start = torch.tensor([a[0] for a in axes], dtype=torch.float64)
    # grid indices each box covers, taken one wider each way: a point on a box face must not be lost to rounding
    i0 = torch.floor((box_lo.double().cpu() - start) / voxel).long().clamp_min(0)
    i1 = torch.minimum(torch.ceil((box_hi.double().cpu() - start) / voxel).long(), shape - 1)
    meets = torch.all(i0 <= i1, 1)
    b0, b1 = i0[meets] // brick, i1[meets] // brick + 1  # brick ranges [b0, b1)
    dims = (shape + brick - 1) // brick
    # a 3D difference array: +1 / -1 at the eight corners of each range, prefix-summed, counts boxes per brick
    diff = torch.zeros(*(dims + 1).tolist(), dtype=torch.int32)
    for corner in range(8):
        pick = [(corner >> axis) & 1 for axis in range(3)]
        idx = tuple(b1[:, a] if pick[a] else b0[:, a] for a in range(3))
        sign = -1 if sum(pick) % 2 else 1
        diff.index_put_(idx, torch.full((len(b0),), sign, dtype=torch.int32), accumulate=True)
    for axis in range(3):
        diff = diff.cumsum(axis)
    return torch.nonzero(diff[: dims[0], : dims[1], : dims[2]] > 0)


def brick_indices(bricks: torch.Tensor, brick: int, shape: tuple[int, int, int]) -> torch.Tensor:
    """Flat grid indices (x slowest) of the grid points in bricks (B, 3), brick by brick."""
    r = torch.arange(brick)
    offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)  # (brick³, 3)
    ijk = (bricks[:, None, :] * brick + offsets[None]).reshape(-1, 3)
    ijk = ijk[torch.all(ijk < torch.tensor(shape), 1)]
    return (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]


def brick_points(bricks: torch.Tensor, brick: int, shape: tuple[int, int, int]) -> int:
    """How many grid points the bricks (B, 3) hold (those on the grid's far faces are cut short)."""
    sides = torch.clamp(torch.tensor(shape) - bricks * brick, max=brick)
    return int(sides.prod(1).sum())


def _quantiles(values: np.ndarray) -> dict:
    if values.size == 0:
        return {}
    qs = (0.5, 0.9, 0.99, 0.999, 1.0)
    return {f"q{q:g}": float(v) for q, v in zip(qs, np.quantile(values, qs))}


@dataclass
class Thresholds:
    """The export's tests in the field's frame: the grid spacing, the length `radius` mode measures opacity over
    (None in alpha and raw modes), and the density a point needs, for fields that can skip the rest cheaply."""

    voxel: float
    voxel_world: float
    step: float | None
    min_density: float


def thresholds(cfg: ExportConfig, fruit_radius: float | None, to_world: Similarity) -> Thresholds:
    """The grid spacing (cfg.voxel_size, else fruit_radius / cfg.voxels_per_radius, world units) and the density
    test, both in the field's frame."""
    if cfg.voxel_size > 0:
        voxel_world = cfg.voxel_size
    elif fruit_radius:
        voxel_world = fruit_radius / cfg.voxels_per_radius
    else:
        raise ConfigError("export.voxel_size is 0 and the fruit radius is unknown; set export.voxel_size or fruit.radius")
    voxel = voxel_world / to_world.scale
    radius = (fruit_radius or voxel_world * cfg.voxels_per_radius) / to_world.scale
    step = {DensityMode.radius: radius, DensityMode.alpha: voxel}.get(cfg.density_mode)
    # taken a hair low (and the threshold capped below 1), since the test itself runs in float32, where
    # 1 - exp(-σ·step) rounds up to 1 for large σ
    exact = cfg.density_threshold if step is None else -math.log1p(-min(cfg.density_threshold, 1 - 1e-6)) / step
    return Thresholds(voxel, voxel_world, step, exact * (1 - 1e-3))


class Grid:
    """The export grid over an ROI: flat indices (x slowest) <-> points."""

    def __init__(self, roi: ROI, voxel: float):
        self.axes = grid_axes(roi, voxel)
        self.shape = tuple(len(a) for a in self.axes)
        self.size = int(np.prod(self.shape))
        self._ax = [torch.as_tensor(a, dtype=torch.float32) for a in self.axes]

    def points(self, idx: torch.Tensor) -> torch.Tensor:
        """Flat grid indices (K,) -> points (K, 3)."""
        plane = self.shape[1] * self.shape[2]
        ix, rem = idx // plane, idx % plane
        return torch.stack([self._ax[0][ix], self._ax[1][rem // self.shape[2]], self._ax[2][rem % self.shape[2]]], 1)


def walk(grid: Grid, bricks: torch.Tensor | None, cfg: ExportConfig, bar):
    """Flat grid indices in chunks of about chunk_points: the whole grid, or the occupied bricks."""
    if bricks is None:
        chunks = (torch.arange(s, min(s + cfg.chunk_points, grid.size)) for s in range(0, grid.size, cfg.chunk_points))
    else:
        per_batch = max(1, cfg.chunk_points // cfg.brick_voxels**3)
        chunks = (brick_indices(bricks[b: b + per_batch], cfg.brick_voxels, grid.shape)
                  for b in range(0, len(bricks), per_batch))
    for idx in chunks:
        bar.update(len(idx))
        yield idx


def supported(chunks, grid: Grid, field: Field, cfg: ExportConfig, min_density: float, device, tested: list):
    """(flat indices, points) of the points the field's support test keeps, regrouped into full chunks, since a
    field query costs the same per point but has a fixed cost per call. `tested` gets True once the field has a
    support test."""
    everywhere = cfg.fruit_threshold <= 0 and min_density <= 0  # even empty space passes: nothing to rule out
    held, n_held = [], 0
    for idx in chunks:
        pts = grid.points(idx)
        near = None if everywhere else field.fruit_support(pts.to(device), cfg.fruit_threshold, min_density)
        if near is not None:
            tested[:] = [True]
            near = near.cpu()
            idx, pts = idx[near], pts[near]
        held.append((idx, pts))
        n_held += len(pts)
        if n_held >= cfg.chunk_points:
            yield torch.cat([i for i, _ in held]), torch.cat([p for _, p in held])
            held, n_held = [], 0
    if n_held:
        yield torch.cat([i for i, _ in held]), torch.cat([p for _, p in held])


def opacity(density: torch.Tensor, step: float | None) -> torch.Tensor:
    """The quantity the density threshold applies to: 1 - exp(-σ·step), or σ itself (raw mode)."""
    return density if step is None else 1 - torch.exp(-density * step)


@torch.no_grad()
def export_fruit_cloud(field: Field, roi: ROI, cfg: ExportConfig, fruit_radius: float | None = None,
                       to_world: Similarity | None = None, device: str | torch.device = "cpu") -> tuple[FruitCloud, ExportStats]:
    """Sample `field` on a grid over `roi` (both in the field's frame) and keep dense fruit points.

    The voxel size is cfg.voxel_size, else fruit_radius / cfg.voxels_per_radius (both in world units;
    converted into the field's frame with `to_world`). Returns the cloud in the world frame.
    """
    to_world = to_world or Similarity()
    t = thresholds(cfg, fruit_radius, to_world)
    field = field.prefiltered(t.voxel)  # fields of discrete primitives (Gaussians) are low-passed to the grid spacing
    grid = Grid(roi, t.voxel)
    # a field that can box in where fruit may be has the grid walked brick by brick, skipping the rest
    everywhere = cfg.fruit_threshold <= 0 and t.min_density <= 0
    boxes = None if everywhere or cfg.brick_voxels <= 0 else field.support_boxes(cfg.fruit_threshold, t.min_density)
    bricks = None if boxes is None else occupied_bricks(*boxes, grid.axes, t.voxel, cfg.brick_voxels)
    n_to_walk = grid.size if bricks is None else brick_points(bricks, cfg.brick_voxels, grid.shape)
    if n_to_walk > cfg.max_grid_points:
        where = "" if bricks is None else f" in the bricks where the field may hold fruit (of {grid.size:.3g})"
        raise ConfigError(f"export grid {grid.shape}: {n_to_walk:.3g} points to test{where} > export.max_grid_points"
                          f"={cfg.max_grid_points:.3g}; raise export.voxel_size or lower export.voxels_per_radius")
    rng = np.random.default_rng(0)
    # the density distribution for the diagnostics, from random grid points (the support test would bias it)
    pick = torch.from_numpy(rng.choice(grid.size, size=min(DIAGNOSTIC_POINTS, grid.size), replace=False))
    sample_measure = opacity(field.query(grid.points(pick).to(device))[0].float().cpu(), t.step)
    # a bounded reservoir of the dense points' fruit probabilities, so it does not grow with the grid
    prob_sample = []
    per_chunk_sample = max(1, DIAGNOSTIC_POINTS // max(1, math.ceil(grid.size / cfg.chunk_points)))
    bar = tqdm(total=n_to_walk, desc="export", unit="pt", unit_scale=True, disable=not cfg.progress)
    keep_idx, keep_rgb, keep_prob, tested = [], [], [], [False]
    n_dense = n_evaluated = 0
    for idx, pts in supported(walk(grid, bricks, cfg, bar), grid, field, cfg, t.min_density, device, tested):
        n_evaluated += len(pts)
        density, fruit_prob, rgb = (v.float().cpu() for v in field.query(pts.to(device)))
        dense = opacity(density, t.step) >= cfg.density_threshold
        kept = dense & (fruit_prob >= cfg.fruit_threshold)
        n_dense += int(dense.sum())
        keep_idx.append(idx[kept])
        keep_rgb.append(rgb[kept])
        keep_prob.append(fruit_prob[kept])
        if dense.any():
            d = fruit_prob[dense].numpy()
            prob_sample.append(d[rng.choice(len(d), size=min(per_chunk_sample, len(d)), replace=False)])
    bar.close()
    # back into grid order (bricks walk it out of order), so a cloud does not depend on how it was walked
    idx = torch.cat([torch.zeros(0, dtype=torch.long), *keep_idx])
    order = torch.argsort(idx)
    points = grid.points(idx[order]).double().numpy()
    rgb = torch.cat([torch.zeros(0, 3), *keep_rgb])[order].numpy()
    prob = torch.cat([torch.zeros(0), *keep_prob])[order].numpy()
    cloud = FruitCloud(to_world.apply_points(points), rgb, prob, t.voxel_world, field.fill)
    stats = ExportStats(grid.shape, grid.size, n_dense, len(points),
                        _quantiles(sample_measure.numpy()) if len(sample_measure) else {},
                        _quantiles(np.concatenate(prob_sample)) if prob_sample else {},
                        n_evaluated if tested[0] or bricks is not None else -1,
                        n_to_walk if bricks is not None else -1)
    warn_if_sparse(stats, cfg)
    return cloud, stats


def warn_if_sparse(stats: ExportStats, cfg: ExportConfig, min_points: int = 100) -> None:
    """Say which threshold removed (nearly) everything, with the value distribution to pick a better one."""
    if stats.n_kept >= min_points:
        return
    name = {DensityMode.radius: "alpha over one fruit radius (1-exp(-σ·r))",
            DensityMode.alpha: "alpha (1-exp(-σ·voxel))"}.get(cfg.density_mode, "σ")
    sampled = stats.n_grid if stats.n_evaluated < 0 else stats.n_evaluated
    where = "grid points" if stats.n_evaluated < 0 else "grid points the field could not rule out"
    if stats.n_evaluated == 0:
        why = (f"the field rules out every grid point: nowhere does it reach both fruit_prob >= "
               f"export.fruit_threshold={cfg.fruit_threshold} and {name} >= export.density_threshold="
               f"{cfg.density_threshold} (check the masks and the fit, or lower a threshold); {name} quantiles "
               f"over random grid points: {stats.density_quantiles}")
    elif stats.n_dense < min_points:
        why = (f"the density threshold removed nearly everything: only {stats.n_dense} of {sampled} {where} "
               f"have {name} >= export.density_threshold={cfg.density_threshold}; {name} quantiles over random "
               f"grid points: {stats.density_quantiles}")
    else:
        why = (f"the fruit threshold removed nearly everything: {stats.n_dense} points are dense but only "
               f"{stats.n_kept} have fruit_prob >= export.fruit_threshold={cfg.fruit_threshold}; fruit_prob quantiles "
               f"among dense points: {stats.fruit_quantiles_dense}")
    warnings.warn(f"export: the fruit cloud has only {stats.n_kept} points; {why}", stacklevel=3)


PROBE_DIRECTIONS = 128  # surface points per shell: a fruit of 8 voxels' radius has ~800 voxels of surface, so
# a point every ~6 voxels, finer than any patch of fruit a view could show
PROBE_SHELLS = (0.8, 1.0)  # radii of the shells probed, relative to the fruit's: a field's surface sits a little
# inside the true one where the fruit is blurred


def shell_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    s = np.sqrt(1 - z**2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], 1)


@torch.no_grad()
def probe_surfaces(field: Field, centres: np.ndarray, radii: np.ndarray, cfg: ExportConfig, fruit_radius: float,
                   to_world: Similarity, device: str | torch.device = "cpu") -> dict[str, np.ndarray]:
    """What the export's tests see on the surfaces of K fruit (centres (K, 3) and radii (K,) in world units):
    per fruit the best density quantity (the one export.density_threshold applies to), the best fruit_prob
    among the points passing the density test (0 where none does) and the best fruit_prob anywhere on it."""
    t = thresholds(cfg, fruit_radius, to_world)
    field = field.prefiltered(t.voxel)
    dirs = shell_directions(PROBE_DIRECTIONS)
    offsets = np.concatenate([s * dirs for s in PROBE_SHELLS])  # (S, 3) on the unit sphere's shells
    inv = to_world.inverse()
    points = inv.apply_points((centres[:, None, :] + radii[:, None, None] * offsets[None]).reshape(-1, 3))
    parts = [field.query(chunk.to(device)) for chunk in torch.from_numpy(points).float().split(cfg.chunk_points)]
    density, fruit_prob = (torch.cat([p[k].float().cpu() for p in parts]) for k in (0, 1))
    measure = opacity(density, t.step).reshape(len(centres), -1)
    fruit_prob = fruit_prob.reshape(len(centres), -1)
    dense = measure >= cfg.density_threshold
    return {"density": measure.max(1).values.numpy(),
            "fruit_prob_dense": torch.where(dense, fruit_prob, torch.zeros(())).max(1).values.numpy(),
            "fruit_prob": fruit_prob.max(1).values.numpy()}


SURFACE_VERDICTS = ("empty", "not_learned", "below_threshold", "passes")


def surface_verdict(density: float, fruit_prob_dense: float, cfg: ExportConfig) -> str:
    """Why the export kept no point of a fruit, from `probe_surfaces`: the field never made it dense (empty),
    made it dense but never fruit (not_learned: fruit_prob < 0.5 everywhere dense), leans fruit but below the
    threshold (below_threshold), or passes both tests somewhere (passes: the grid or a support test lost it)."""
    if density < cfg.density_threshold:
        return "empty"
    if fruit_prob_dense >= cfg.fruit_threshold:
        return "passes"
    return "below_threshold" if fruit_prob_dense >= 0.5 else "not_learned"
