"""Cameras + sparse points in any frame -> the canonical frame (z up, origin at the look-at point, unit = median
camera distance) and the main tree's region of interest in it.

SfM hands back poses with arbitrary scale, orientation and origin. Everything that reasons in "up",
"ground" or "box around the tree" (the ROI, the backends' modelled box and background, the export grid,
the counter's fruit axes) needs a frame where z is up and the tree is at the origin; this module finds
one from the data alone and keeps it as a `Similarity`, so outputs still go back to the input frame.

- Up: the mean of the cameras' up vectors (around a ring or hemisphere the tilt toward the tree cancels),
  cross-checked with a ground plane fitted to the sparse points. Where the two agree, the ground's
  normal wins: it is gravity itself, while the cameras' mean keeps whatever tilt a partial ring leaves.
- Origin: the point the optical axes converge on. Unit: the median camera distance to it. x: toward
  the first camera, so the frame of a rotated, scaled and shifted copy of a dataset is the same frame.
- ROI: the space that (nearly) every view sees, cut at the ground. A photographer frames the tree, so
  the tree is inside every view while neighbours and the ground's far parts are not. A crown taller or wider
  than that space is cut where fewer views see it; once the fruit are counted, each face that counted fruit
  press against moves out to the box the fit modelled (`grow_to_fruit`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from enum import Enum

import numpy as np

from fruitsplat.capture import ROI, Cameras, nearest_point_to_axes
from fruitsplat.domains import fraction, knob, non_negative
from fruitsplat.frames import Similarity

# the ground plane: RANSAC over the sparse points, among planes near the cameras' up
GROUND_MAX_ANGLE_DEG = 25.0  # a plane tilted more than this from the cameras' up is not the ground
GROUND_INLIER_DISTANCE = 0.01  # RANSAC inlier band, share of the median camera distance
GROUND_MIN_FRACTION = 0.05  # the ground plane must hold at least this share of the sparse points
RANSAC_ITERATIONS = 1000  # plane hypotheses; the ground holds a large share of the points, so few are needed
RANSAC_SEED = 0  # a fixed draw: the same capture always gets the same frame
# the ROI search
ROI_GRID = 64  # visibility grid cells per side when searching the ROI
ROI_CUT_DENSITY = 0.5  # warn when the sparse points just outside an ROI face are this dense relative to inside


class FrameMode(str, Enum):
    auto = "auto"  # canonical when the dataset gives no ROI (an ROI is axis-aligned in the frame it came in)
    canonical = "canonical"
    input = "input"


class UpFrom(str, Enum):
    auto = "auto"  # the ground plane where it agrees with the cameras, else the cameras
    cameras = "cameras"
    ground = "ground"


@dataclass
class FrameOptions:
    """Mirrors `data.frame` (conf/data/*.yaml): how the canonical frame and the ROI are found."""

    mode: FrameMode = FrameMode.auto  # auto | canonical | input
    up: UpFrom = UpFrom.auto  # auto | cameras | ground
    # the ROI holds the space inside the images of at least this share of views
    roi_visible_fraction: float = knob(0.8, fraction)
    # the ROI starts this far above the ground (share of the camera distance): fallen fruit lie on the ground
    roi_ground_clearance: float = knob(0.04, non_negative("a share of the camera distance >= 0"))
    roi_follows_fruit: bool = True  # the faces of the ROI found here that counted fruit press against move out


@dataclass(frozen=True)
class Ground:
    """A plane fitted to the sparse points: unit normal pointing up and a point on it (input frame)."""

    normal: np.ndarray  # (3,)
    point: np.ndarray  # (3,)
    inliers: int
    total: int


@dataclass(frozen=True)
class Orientation:
    """The canonical frame found for a capture."""

    to_canonical: Similarity  # input frame -> canonical frame
    up: np.ndarray  # (3,) unit up in the input frame
    up_from: str  # "ground" | "cameras"
    camera_up_coherence: float  # |mean of the cameras' unit up vectors|: 1 when they all agree
    ground: Ground | None
    ground_angle_deg: float | None  # between the cameras' up and the ground normal

    @property
    def ground_height(self) -> float | None:
        """Canonical z of the ground plane under the origin, or None without a ground plane."""
        if self.ground is None:
            return None
        p = self.to_canonical.apply_points(self.ground.point)
        return float(p[2])

    def summary(self) -> dict:
        return {"up_input": self.up.round(6).tolist(), "up_from": self.up_from,
                "camera_up_coherence": round(self.camera_up_coherence, 4),
                "ground_angle_deg": None if self.ground_angle_deg is None else round(self.ground_angle_deg, 3),
                "ground_inliers": None if self.ground is None else f"{self.ground.inliers}/{self.ground.total}",
                "to_canonical": self.to_canonical.matrix().round(9).tolist()}


def camera_up(cameras: Cameras) -> tuple[np.ndarray, float]:
    """Unit mean of the cameras' up vectors (OpenCV: -y) in world coordinates, and its length before normalising."""
    mean = -cameras.c2w[:, :3, 1].mean(0)
    length = float(np.linalg.norm(mean))
    if length < 1e-6:
        raise ValueError("the cameras' up vectors cancel out; the capture has no common up direction")
    return mean / length, length


def fit_ground(points: np.ndarray, up: np.ndarray, unit: float) -> Ground | None:
    """RANSAC plane among planes within `GROUND_MAX_ANGLE_DEG` of `up`, then a least-squares refit of its
    inliers; None when no such plane holds `GROUND_MIN_FRACTION` of the points. `unit`: a scene length."""
    if points is None or len(points) < 10:
        return None
    rng = np.random.default_rng(RANSAC_SEED)
    band = GROUND_INLIER_DISTANCE * unit
    min_cos = np.cos(np.radians(GROUND_MAX_ANGLE_DEG))
    triples = points[rng.integers(0, len(points), (RANSAC_ITERATIONS, 3))]  # (T, 3, 3)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    normals = normals[ok] / length[ok, None]
    anchors = triples[ok, 0]
    normals *= np.sign(normals @ up)[:, None]
    keep = normals @ up >= min_cos
    normals, anchors = normals[keep], anchors[keep]
    if not len(normals):
        return None
    best, best_n = None, -1
    for start in range(0, len(normals), 128):  # (128, P) distance blocks bound the memory
        d = np.abs((points[None] - anchors[start : start + 128, None]) @ normals[start : start + 128, :, None])[..., 0]
        counts = (d < band).sum(1)
        j = int(counts.argmax())
        if counts[j] > best_n:
            best_n, best = int(counts[j]), d[j] < band
    if best_n < max(3, GROUND_MIN_FRACTION * len(points)):
        return None
    inliers = points[best]
    centre = inliers.mean(0)
    normal = np.linalg.svd(inliers - centre)[2][2]
    normal = normal if normal @ up > 0 else -normal
    return Ground(normal, centre, best_n, len(points))


def orient(cameras: Cameras, points: np.ndarray | None, opts: FrameOptions | None = None) -> Orientation:
    """The canonical frame of a capture from its cameras (and sparse points, for the ground)."""
    opts = opts or FrameOptions()
    up_cams, coherence = camera_up(cameras)
    centre = nearest_point_to_axes(cameras)
    unit = float(np.median(np.linalg.norm(cameras.centres - centre, axis=1)))
    if not np.isfinite(unit) or unit <= 0:
        raise ValueError("the cameras all sit at the point they look at; the capture has no scale")
    ground = None if UpFrom(opts.up) is UpFrom.cameras else fit_ground(points, up_cams, unit)
    angle = None if ground is None else float(np.degrees(np.arccos(np.clip(ground.normal @ up_cams, -1, 1))))
    if UpFrom(opts.up) is UpFrom.ground and ground is None:
        raise ValueError("data.frame.up=ground but no ground plane was found in the sparse points")
    up, up_from = (ground.normal, "ground") if ground is not None else (up_cams, "cameras")
    x = cameras.centres[0] - centre
    x = x - (x @ up) * up
    if np.linalg.norm(x) < 1e-9 * unit:  # the first camera looks straight down: any horizontal axis will do
        x = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(up, x), up])  # rows: the canonical axes in input coordinates
    to_canonical = Similarity(1.0 / unit, rotation, -(rotation @ centre) / unit)
    return Orientation(to_canonical, up, up_from, coherence, ground, angle)


def visible_fraction(cameras: Cameras, points: np.ndarray) -> np.ndarray:
    """(M, 3) points -> (M,) fraction of the views in whose image (in front of the camera) each point falls."""
    seen = np.zeros(len(points))
    for i in range(len(cameras)):
        uv, z = cameras.project(i, points)
        seen += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cameras.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cameras.height)
    return seen / max(len(cameras), 1)


def roi_floor(cameras: Cameras, ground_height: float | None, opts: FrameOptions | None = None) -> float | None:
    """The canonical z below which no ROI reaches: `roi_ground_clearance` above the ground (fallen fruit lie
    on it), or None without a ground plane."""
    opts = opts or FrameOptions()
    if ground_height is None:
        return None
    return ground_height + opts.roi_ground_clearance * float(np.median(np.linalg.norm(cameras.centres, axis=1)))


FACES = ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")  # ROI.to_list() order


def pressed_faces(roi: ROI, centres: np.ndarray, radius: float) -> dict[str, int]:
    """Face name -> how many fruit centres (M, 3) lie within `radius` of it or past it: fruit that cross the face."""
    c = np.asarray(centres, float).reshape(-1, 3)
    lo, hi = np.asarray(roi.lo), np.asarray(roi.hi)
    near = np.concatenate([c - lo < radius, hi - c < radius], axis=1)  # (M, 6) in FACES order
    return {face: int(n) for face, n in zip(FACES, near.sum(0)) if n}


def grow_to_fruit(roi: ROI, centres: np.ndarray, radius: float, room: ROI) -> tuple[ROI, dict[str, int]]:
    """An ROI found from the views, moved out to `room`'s face (the box the fit modelled, in the same frame) at
    each face that counted fruit (centres (M, 3)) press against, since the crown goes on past a face that fruit
    cross; with the faces that moved and how many fruit pressed on each."""
    pressed = pressed_faces(roi, centres, radius)
    bounds = np.array(roi.to_list())
    room_bounds = np.array(room.to_list())
    moved = {}
    for i, face in enumerate(FACES):
        further = room_bounds[i] < bounds[i] if i < 3 else room_bounds[i] > bounds[i]
        if face in pressed and further:
            bounds[i] = room_bounds[i]
            moved[face] = pressed[face]
    return ROI.from_list(bounds.tolist()), moved


def crown_roi(cameras: Cameras, ground_height: float | None, opts: FrameOptions | None = None) -> ROI:
    """The ROI in the canonical frame: the box of the space inside the images of `roi_visible_fraction`
    of the views, from `roi_ground_clearance` above the ground (when one was found) upward."""
    opts = opts or FrameOptions()
    reach = float(np.median(np.linalg.norm(cameras.centres, axis=1)))  # 1 in a canonical frame
    axis = np.linspace(-reach, reach, ROI_GRID)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[np.linalg.norm(grid[:, :2], axis=1) < np.linalg.norm(cameras.centres[:, :2], axis=1).min()]
    inside = grid[visible_fraction(cameras, grid) >= opts.roi_visible_fraction]
    if len(inside) < 8:
        raise ValueError(f"no space is inside the images of {opts.roi_visible_fraction:.0%} of the views; "
                         "the cameras do not look at one common region (set data.roi)")
    cell = axis[1] - axis[0]
    lo, hi = inside.min(0) - cell / 2, inside.max(0) + cell / 2
    floor = roi_floor(cameras, ground_height, opts)
    if floor is not None:
        lo[2] = max(lo[2], floor)
    if not np.all(hi > lo):
        raise ValueError("the region every view sees lies below the ground; set data.roi")
    return ROI(tuple(lo), tuple(hi))


def roi_cut_report(roi: ROI, points: np.ndarray | None, ground_height: float | None,
                   opts: FrameOptions | None = None) -> list[str]:
    """A line per ROI face that cuts through dense sparse points: the points in a slab just outside the
    face against the ROI's mean density (points on the ground plane are left out)."""
    opts = opts or FrameOptions()
    if points is None or len(points) < 20:
        return []
    pts = points
    if ground_height is not None:
        pts = pts[pts[:, 2] > ground_height + GROUND_INLIER_DISTANCE * 2]
    inside = roi.contains(pts)
    if inside.sum() < 20:
        return []
    lo, hi, size = np.asarray(roi.lo), np.asarray(roi.hi), roi.size
    density = inside.sum() / np.prod(size)
    lines = []
    for axis, name in enumerate("xyz"):
        slab = 0.1 * size[axis]
        for side, face in (("min", lo[axis]), ("max", hi[axis])):
            other = [a for a in range(3) if a != axis]
            within = np.all((pts[:, other] >= lo[other]) & (pts[:, other] <= hi[other]), axis=1)
            if side == "min":
                near = within & (pts[:, axis] < face) & (pts[:, axis] >= face - slab)
            else:
                near = within & (pts[:, axis] > face) & (pts[:, axis] <= face + slab)
            outside_density = near.sum() / (slab * np.prod(size[other]))
            if outside_density > ROI_CUT_DENSITY * density and near.sum() >= 10:
                lines.append(f"the ROI's {name}{side} face cuts dense sparse points: {int(near.sum())} points in the "
                             f"slab just outside it, {outside_density / density:.2f}x the density inside "
                             f"({int(inside.sum())} points); check data.roi or data.frame.roi_visible_fraction")
    return lines


def place(cameras: Cameras, points: np.ndarray | None, opts: FrameOptions | None = None) -> tuple[Orientation, ROI]:
    """The canonical frame and the crown's ROI in it, with a warning per ROI face cutting dense points."""
    opts = opts or FrameOptions()
    o = orient(cameras, points, opts)
    if o.ground_angle_deg is not None and o.ground_angle_deg > 10:
        warnings.warn(f"frame: the ground plane is {o.ground_angle_deg:.1f}° off the cameras' mean up; using the "
                      "ground's normal as up (set data.frame.up=cameras to use the cameras')", stacklevel=2)
    cams = cameras.transformed(o.to_canonical)
    pts = None if points is None else o.to_canonical.apply_points(points)
    roi = crown_roi(cams, o.ground_height, opts)
    for line in roi_cut_report(roi, pts, o.ground_height, opts):
        warnings.warn(line, stacklevel=2)
    return o, roi
