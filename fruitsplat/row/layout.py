"""Cameras + sparse points of a walk past a row -> RowLayout: the row frame and each tree's cell, ROI and views.

- Up: the mean of the cameras' up vectors (a walker holds the camera level; the tilts cancel along the walk).
- Row axis: the level direction the cameras look least along (they look across the row). Row line: where the optical axes meet in the
  cross-section (y, z), so a walk down one side finds the row as well as one down both.
- Ground: a plane fitted to the sparse points, else the lowest points under the row.
- Trees: peaks of the sparse points' density along the axis at trunk height (below the crowns), each kept only
  with a crown above it (a post has none), or `row.trees` / `row.spacing_m` as hints. A tree's cell reaches
  halfway to its neighbours; its ROI reaches `row.margin` of a spacing further, so a fruit on the boundary is
  whole in both fits, and is counted in the cell that holds its centre (merge.py).
- Lengths are in the input frame's units, each derived from D, the median distance of the cameras from the row.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fruitsplat.capture import ROI, Cameras
from fruitsplat.errors import DatasetError
from fruitsplat.frames import Similarity
from fruitsplat.orient import camera_up, fit_ground
from fruitsplat.row.config import RowConfig

LAYOUT = "row.json"
BAND = 0.35  # the row is the points within this many D of its line (the neighbouring rows stand further off)
TRUNK_ZONE = (0.05, 0.25)  # trunks: this share of the row's height above the ground (the crowns start higher)
CROWN_ABOVE = 0.3  # crowns: above this share of the row's height
BIN = 1 / 50  # density histogram along the axis, in D
MIN_SEPARATION = 0.2  # without a spacing hint two trunks are at least this many D apart (0.6 m at 3 m away)
MIN_PROMINENCE = 0.2  # a trunk peak rises at least this share of the highest one above its surroundings
MIN_CROWN = 0.3  # ... and carries at least this share of the median peak's crown points, not counting its own
COLUMN = 0.05  # column (this many D around it): a post's top is no crown
MAX_CROWN_OFFSET = 0.35  # ... centred on it: their mean lies within this share of the separation (a post under a
# crown's edge has the crown to one side)
GROUND_CLEARANCE = 0.04  # the ROIs start this many D above the ground (fallen fruit lie on it)
VIEW_GRID = (4, 3, 4)  # points of a cell's box projected to tell which views see the tree
VIEW_INSIDE = 0.5  # a view sees a tree when this share of those points falls inside its image


@dataclass
class TreeCell:
    """One tree of a row, in the row frame."""

    id: int
    trunk: list[float]  # [x, y, z] base of the trunk (or the cell's centre on the ground, from a hint)
    cell: list[float]  # [lo, hi): the x-extent of the ground that is this tree's
    roi: list[float]  # [xmin, ymin, zmin, xmax, ymax, zmax]: the cell and its margins, what the job fits
    views: list[str]  # names of the views that see the tree


@dataclass
class RowLayout:
    """The row frame (x along the row, y across, z up; origin on the row's line at the ground, input units) and
    its trees in order along x."""

    to_row: Similarity  # input frame -> row frame
    trees: list[TreeCell]
    found_from: str  # trunks | row.trees | row.spacing_m | row.json
    distance: float  # D: median camera distance from the row's line (input units)
    dropped: list[dict] = field(default_factory=list)  # trees at the ends too few views see

    def tree(self, tree_id: int) -> TreeCell:
        for t in self.trees:
            if t.id == tree_id:
                return t
        raise DatasetError(f"row.tree={tree_id}: the layout has trees {[t.id for t in self.trees]}")

    def cell_of(self, x: np.ndarray) -> np.ndarray:
        """(M,) row-frame x -> (M,) id of the tree whose cell holds it (the nearest cell beyond the row's ends)."""
        lo = np.array([t.cell[0] for t in self.trees])
        idx = np.clip(np.searchsorted(lo, x, side="right") - 1, 0, len(self.trees) - 1)
        return np.array([t.id for t in self.trees])[idx]

    def to_json(self) -> dict:
        return {"frame": "row: x along the row, y across, z up; origin on the row's line at the ground",
                "to_row": self.to_row.matrix().tolist(), "found_from": self.found_from, "distance": self.distance,
                "trees": [vars(t) for t in self.trees], "dropped": self.dropped}

    @staticmethod
    def from_json(record: dict, where: str) -> "RowLayout":
        try:
            trees = [TreeCell(int(t["id"]), list(map(float, t["trunk"])), list(map(float, t["cell"])),
                              list(map(float, t["roi"])), [str(v) for v in t["views"]]) for t in record["trees"]]
            layout = RowLayout(Similarity.from_matrix(np.asarray(record["to_row"], float)), trees,
                               str(record.get("found_from", "row.json")), float(record["distance"]),
                               list(record.get("dropped", [])))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{where}: not a row layout ({type(e).__name__}: {e}); expected the keys "
                               "to_row, distance and trees (id, trunk, cell, roi, views) as fruitsplat-row writes them")
        if not trees:
            raise DatasetError(f"{where}: 'trees' is empty")
        cells = np.array([t.cell for t in trees])
        if np.any(cells[:, 1] <= cells[:, 0]) or np.any(cells[1:, 0] < cells[:-1, 1] - 1e-9):
            raise DatasetError(f"{where}: the trees' cells must be ordered along x and must not overlap")
        for t in trees:
            ROI.from_list(t.roi)
        return layout


def write_layout(layout: RowLayout, path: Path) -> None:
    from fruitsplat.io.images import write_json

    write_json(path, layout.to_json())


def read_layout(path: str | Path) -> RowLayout:
    path = Path(path).expanduser()
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"row.layout={path}: file not found") from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"row.layout={path}: cannot read it as JSON ({e})") from None
    return RowLayout.from_json(record, str(path))


def row_frame(cameras: Cameras, points: np.ndarray | None) -> tuple[Similarity, float]:
    """The row frame (input -> row) and D, the median distance of the cameras from the row's line."""
    up, _ = camera_up(cameras)
    centres, forward = cameras.centres, cameras.forward
    # the axis is the level direction the cameras look least along: they look across the row (the path's long
    # axis is no guide: a walk down both sides of a short row is wider than long)
    level = forward - np.outer(forward @ up, up)
    x = np.linalg.eigh(level.T @ level + np.outer(up, up) * (level**2).sum())[1][:, 0]
    x /= np.linalg.norm(x)
    if (centres[0] - centres.mean(0)) @ x > 0:  # the walk starts at the row's low-x end
        x = -x
    y = np.cross(up, x)
    # the row's line in the cross-section: nearest point to the optical axes projected onto (y, up)
    o = np.stack([centres @ y, centres @ up], 1)
    f = np.stack([forward @ y, forward @ up], 1)
    w = (f**2).sum(1)  # cameras looking along the row say little about where it is across
    fn = f / np.maximum(np.sqrt(w), 1e-12)[:, None]
    proj = np.eye(2)[None] - fn[:, :, None] * fn[:, None, :]
    a = (w[:, None, None] * proj).sum(0)
    b = np.einsum("n,nij,nj->i", w, proj, o)
    y0, z_line = np.linalg.lstsq(a, b, rcond=None)[0]
    across = np.abs(o[:, 0] - y0)
    side_on = w > 0.5  # cameras looking across the row
    distance = float(np.median(across[side_on] if side_on.sum() >= 2 else across))
    if not np.isfinite(distance) or distance <= 0:
        raise DatasetError("row: the cameras stand on the row's line; a walk past a row looks at it from beside it")
    along = centres @ x
    origin_x = (along.min() + along.max()) / 2
    ground_z = _ground_height(points, up, y, y0, distance, z_line)
    rotation = np.stack([x, y, up])
    origin = origin_x * x + y0 * y + ground_z * up
    return Similarity(1.0, rotation, -(rotation @ origin)), distance


def _ground_height(points, up, y, y0, distance, fallback) -> float:
    """Height (along up) of the ground under the row: a fitted plane, else the 2nd percentile of the points near the
    row's line, else (no points) the height the optical axes meet at."""
    if points is None or len(points) < 20:
        return float(fallback)
    near = points[np.abs(points @ y - y0) < BAND * distance]
    ground = fit_ground(points, up, distance)
    if ground is not None:
        return float(ground.point @ up)
    return float(np.percentile((near if len(near) >= 20 else points) @ up, 2))


def _peaks(values: np.ndarray, lo: float, hi: float, bin_w: float, min_sep: float) -> tuple[np.ndarray, np.ndarray]:
    """Peaks of the smoothed density of `values` on [lo, hi]: positions and prominences."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    bins = max(8, int(np.ceil((hi - lo) / bin_w)))
    hist, edges = np.histogram(values, bins=bins, range=(lo, hi))
    smooth = gaussian_filter1d(hist.astype(float), 1.5)
    if smooth.max() <= 0:
        return np.empty(0), np.empty(0)
    idx, props = find_peaks(smooth, distance=max(1, int(min_sep / bin_w)), prominence=MIN_PROMINENCE * smooth.max())
    centres = (edges[:-1] + edges[1:]) / 2
    return centres[idx], props["prominences"]


def _crown_offset(crown_x: np.ndarray, x: float, min_sep: float) -> float:
    """How far off `x` the crown points within one separation of it are centred, in separations."""
    near = crown_x[np.abs(crown_x - x) < min_sep]
    return float(abs(near.mean() - x) / min_sep) if len(near) else np.inf


@dataclass
class RowPoints:
    """The sparse points on the row (row frame), split by height."""

    height: float  # the row's height: 99th percentile of the points on it
    trunk: np.ndarray  # (P, 3) points at trunk height
    crown: np.ndarray  # (Q, 3) points in the crowns
    lo: float  # the crowns' extent along the row
    hi: float


def row_points(pts: np.ndarray, distance: float) -> RowPoints:
    """Row-frame points -> those on the row (within BAND D of its line, above the ground), by height."""
    band = pts[(np.abs(pts[:, 1]) < BAND * distance) & (pts[:, 2] > 0)]
    if len(band) < 20:
        raise DatasetError("row: fewer than 20 sparse points on the row; cannot find its trees (give row.layout)")
    height = float(np.percentile(band[:, 2], 99))
    trunk = band[(band[:, 2] > TRUNK_ZONE[0] * height) & (band[:, 2] < TRUNK_ZONE[1] * height)]
    crown = band[band[:, 2] > CROWN_ABOVE * height]
    lo, hi = np.percentile(crown[:, 0], [0.5, 99.5]) if len(crown) >= 20 else (band[:, 0].min(), band[:, 0].max())
    return RowPoints(height, trunk, crown, float(lo), float(hi))


def find_trunks(row: RowPoints, distance: float, opts: RowConfig) -> tuple[np.ndarray, str]:
    """The row's points -> trunk x positions (sorted) and what they were found from."""
    trunk, crown, lo, hi = row.trunk, row.crown, row.lo, row.hi
    min_sep = 0.6 * opts.spacing_m if opts.spacing_m else MIN_SEPARATION * distance
    found = np.empty(0)
    if len(trunk) >= 10:
        x, prominence = _peaks(trunk[:, 0], lo - min_sep, hi + min_sep, BIN * distance, min_sep)
        crown_pts = np.array([((np.abs(crown[:, 0] - xi) < min_sep / 2)
                               & (np.hypot(crown[:, 0] - xi, crown[:, 1]) > COLUMN * distance)).sum() for xi in x])
        offset = np.array([_crown_offset(crown[:, 0], xi, min_sep) for xi in x])
        keep = (crown_pts >= MIN_CROWN * np.median(crown_pts)) & (offset < MAX_CROWN_OFFSET) if len(x) else \
            np.zeros(0, bool)
        x, prominence = x[keep], prominence[keep]
        if opts.trees is not None and len(x) > opts.trees:
            x = x[np.sort(np.argsort(-prominence)[: opts.trees])]
        found = np.sort(x)
    if opts.trees is not None and len(found) != opts.trees:  # trunks hidden: equal cells along the crowns
        edges = np.linspace(lo, hi, opts.trees + 1)
        return (edges[:-1] + edges[1:]) / 2, "row.trees"
    if not len(found) and opts.spacing_m:
        n = max(1, int(round((hi - lo) / opts.spacing_m)))
        edges = np.linspace(lo, hi, n + 1)
        return (edges[:-1] + edges[1:]) / 2, "row.spacing_m"
    if not len(found):
        raise DatasetError("row: no trunks found in the sparse points; give row.trees or row.spacing_m")
    return found, "trunks"


def _cells(trunks: np.ndarray, crown_lo: float, crown_hi: float, spacing: float) -> np.ndarray:
    """(T,) sorted trunk x -> (T, 2) cells: halfway between trunks; the end cells reach half a spacing out, further
    where the crowns do, but never more than a spacing."""
    mid = (trunks[1:] + trunks[:-1]) / 2
    first = np.clip(crown_lo, trunks[0] - spacing, trunks[0] - spacing / 2)
    last = np.clip(crown_hi, trunks[-1] + spacing / 2, trunks[-1] + spacing)
    return np.stack([np.r_[first, mid], np.r_[mid, last]], 1)


def views_seeing(cameras: Cameras, box: ROI) -> np.ndarray:
    """(N,) bool: the views inside whose image at least VIEW_INSIDE of a grid over `box` falls."""
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(box.lo, box.hi, VIEW_GRID)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return np.array([cameras.pixels(i, grid)[2].mean() >= VIEW_INSIDE for i in range(len(cameras))])


def find_layout(cameras: Cameras, points: np.ndarray | None, names: list[str], opts: RowConfig) -> RowLayout:
    """The row's layout from its cameras (input frame) and sparse points."""
    if points is None or len(points) < 20:
        raise DatasetError("row: the dataset has no sparse points (ply_file_path or a COLMAP model), which the row's "
                           "trees are found from; give row.layout")
    to_row, distance = row_frame(cameras, points)
    row = row_points(to_row.apply_points(points), distance)
    trunks, found_from = find_trunks(row, distance, opts)
    spacing = opts.spacing_m or (float(np.median(np.diff(trunks))) if len(trunks) > 1 else 2 * BAND * distance)
    crown, height = row.crown, row.height
    cells = _cells(trunks, row.lo, row.hi, spacing)
    margin = opts.margin * spacing
    cams = cameras.transformed(to_row)
    trees, dropped = [], []
    for k, (x, (lo, hi)) in enumerate(zip(trunks, cells)):
        mine = crown[(crown[:, 0] >= lo) & (crown[:, 0] < hi)]
        width = float(np.percentile(np.abs(mine[:, 1]), 99.5)) if len(mine) >= 20 else BAND * distance
        top = float(np.percentile(mine[:, 2], 99.5)) if len(mine) >= 20 else height
        core = ROI((lo, -width, GROUND_CLEARANCE * distance), (hi, width, top))
        seeing = views_seeing(cams, core)
        roi = [lo - margin, -min(width + margin, 0.8 * distance), GROUND_CLEARANCE * distance,
               hi + margin, min(width + margin, 0.8 * distance), top + margin]
        trees.append(TreeCell(k, [float(x), 0.0, 0.0], [float(lo), float(hi)], [float(v) for v in roi],
                              [names[i] for i in np.flatnonzero(seeing)]))
    median_views = float(np.median([len(t.views) for t in trees]))
    from fruitsplat.io import MIN_VIEWS

    kept = []
    for t in trees:
        if len(t.views) >= max(MIN_VIEWS, opts.min_view_share * median_views):
            kept.append(t)
        else:
            dropped.append({"trunk": t.trunk, "views": len(t.views), "reason": "too few views see it"})
    for new_id, t in enumerate(kept):  # ids run 0, 1, ... along the row
        t.id = new_id
    if not kept:
        raise DatasetError("row: no tree is seen by enough views")
    return RowLayout(to_row, kept, found_from, distance, dropped)
