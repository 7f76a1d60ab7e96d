"""The capture model: posed pinhole cameras, images, fruit masks, region of interest and optional ground truth.

Everything in a `Capture` is in one world frame (see `fruitsplat.frames`): cameras are OpenCV
camera-to-world (x right, y down, z forward), images (N, H, W, 3) uint8 as read from the files (a quarter of
float32's memory: 350 photos at 1600 px are 1.8 GB) or float32 in [0, 1] once resampled, masks float32
(N, H, W) in [0, 1] where 1 means fruit. `image(i)` and `float_images()` give float32 either way.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Sequence

import cv2
import numpy as np

from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity


def as_float(images: np.ndarray) -> np.ndarray:
    """uint8 colours (0..255) -> float32 in [0, 1]; float arrays are returned as they are."""
    return images.astype(np.float32) / np.float32(255.0) if images.dtype == np.uint8 else images


def resize_area(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Area-average resize to (width, height): each output pixel is the mean of its footprint. Float images and
    masks are fractions in [0, 1], which the sums can round a hair past (a loss like BCE refuses 1 + 1e-7)."""
    if image.shape[1::-1] == size:
        return image
    out = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return out if out.dtype == np.uint8 else np.clip(out, 0.0, 1.0, out=out)


@dataclass
class Cameras:
    """N pinhole cameras sharing one image size; distortion has been removed at load time."""

    c2w: np.ndarray  # (N, 4, 4) float64, OpenCV camera-to-world
    fx: np.ndarray  # (N,) pixels
    fy: np.ndarray  # (N,) pixels
    cx: np.ndarray  # (N,) pixels, x of the principal point (pixel centres at +0.5)
    cy: np.ndarray  # (N,) pixels
    width: int
    height: int

    def __post_init__(self) -> None:
        self.c2w = np.asarray(self.c2w, dtype=np.float64).reshape(-1, 4, 4)
        n = len(self.c2w)
        for name in ("fx", "fy", "cx", "cy"):
            value = np.broadcast_to(np.asarray(getattr(self, name), dtype=np.float64), (n,)).copy()
            setattr(self, name, value)
        self.width, self.height = int(self.width), int(self.height)

    def __len__(self) -> int:
        return len(self.c2w)

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates."""
        return self.c2w[:, :3, 3]

    @property
    def forward(self) -> np.ndarray:
        """(N, 3) unit optical axes (camera +z) in world coordinates."""
        return self.c2w[:, :3, 2]

    def K(self, i: int) -> np.ndarray:
        """3x3 intrinsic matrix of view i."""
        return np.array([[self.fx[i], 0.0, self.cx[i]], [0.0, self.fy[i], self.cy[i]], [0.0, 0.0, 1.0]])

    def subset(self, idx: Sequence[int] | np.ndarray) -> "Cameras":
        idx = np.asarray(idx, dtype=np.int64)
        return Cameras(self.c2w[idx], self.fx[idx], self.fy[idx], self.cx[idx], self.cy[idx], self.width, self.height)

    def scaled(self, factor: float) -> "Cameras":
        """Cameras for images resized by 1/factor (intrinsics follow the pixel-centre convention)."""
        w, h = round(self.width / factor), round(self.height / factor)
        sx, sy = w / self.width, h / self.height
        return Cameras(self.c2w.copy(), self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, w, h)

    def transformed(self, sim: Similarity) -> "Cameras":
        return replace(self, c2w=sim.apply_c2w(self.c2w))

    def rays_at(self, i: int, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays of view i through continuous pixel coordinates (u, v) (pixel centre of (0,0) is (0.5, 0.5)).

        Returns origins (M, 3) and unit directions (M, 3) in world coordinates, float64.
        """
        u = np.asarray(u, dtype=np.float64).ravel()
        v = np.asarray(v, dtype=np.float64).ravel()
        d_cam = np.stack([(u - self.cx[i]) / self.fx[i], (v - self.cy[i]) / self.fy[i], np.ones_like(u)], -1)
        d_world = d_cam @ self.c2w[i, :3, :3].T
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        origins = np.broadcast_to(self.c2w[i, :3, 3], d_world.shape).copy()
        return origins, d_world

    def rays(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre of view i, row-major: origins, directions, each (H*W, 3)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return self.rays_at(i, u + 0.5, v + 0.5)

    def project(self, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (M, 3) -> pixel coordinates (M, 2) in view i and depth along the optical axis (M,)."""
        w2c = np.linalg.inv(self.c2w[i])
        p_cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx[i] * p_cam[:, 0] / z + self.cx[i], self.fy[i] * p_cam[:, 1] / z + self.cy[i]], -1)
        return uv, z

    def pixels(self, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World points (M, 3) -> the pixel each falls in within view i's image, column u and row v (M,) int64 (0
        where it falls outside), whether it falls inside (M,) bool (in front of the camera, within the image),
        and its depth along the optical axis (M,)."""
        uv, z = self.project(i, points)
        with np.errstate(invalid="ignore"):  # points in the camera's plane project to inf or nan
            u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (z > 0) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        return np.where(inside, u, 0).astype(np.int64), np.where(inside, v, 0).astype(np.int64), inside, z


@dataclass(frozen=True)
class ROI:
    """Axis-aligned region of interest in world coordinates; fruit outside it is never counted."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(hi > lo):
            raise ValueError(f"ROI needs lo < hi, three finite numbers each; got lo={self.lo} hi={self.hi}")
        object.__setattr__(self, "lo", tuple(float(x) for x in lo))
        object.__setattr__(self, "hi", tuple(float(x) for x in hi))

    @staticmethod
    def from_list(values: Sequence[float]) -> "ROI":
        """From [xmin, ymin, zmin, xmax, ymax, zmax]."""
        if len(values) != 6:
            raise ValueError(f"ROI needs 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {list(values)}")
        return ROI(tuple(values[:3]), tuple(values[3:]))

    def to_list(self) -> list[float]:
        return [*self.lo, *self.hi]

    @property
    def centre(self) -> np.ndarray:
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.hi) - np.asarray(self.lo)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) -> (M,) bool."""
        p = np.asarray(points)
        return np.all((p >= np.asarray(self.lo)) & (p <= np.asarray(self.hi)), axis=-1)

    def transformed(self, sim: Similarity) -> "ROI":
        """Bounding box of the transformed box (exact for axis-aligned rotations)."""
        corners = np.array(np.meshgrid(*zip(self.lo, self.hi), indexing="ij")).reshape(3, -1).T
        moved = sim.apply_points(corners)
        return ROI(tuple(moved.min(0)), tuple(moved.max(0)))


@dataclass(frozen=True)
class FruitSpec:
    """The fruit being counted. `radius` is the nominal semi-axis along the fruit's long axis, in world units."""

    name: str = "apple"
    shape: str = "sphere"  # sphere | ellipsoid | pear
    radius: float | None = None  # world units; None = unknown, estimate from data
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0)  # semi-axes relative to radius (x, y, z)


@dataclass
class Truth:
    """Ground-truth fruit, e.g. from a synthetic scene's fruits.json (K fruit)."""

    ids: np.ndarray  # (K,) int
    centres: np.ndarray  # (K, 3) world units
    radii: np.ndarray  # (K, 3) semi-axes, world units
    on_tree: np.ndarray  # (K,) bool: False for fallen fruit
    in_roi: np.ndarray  # (K,) bool
    n_views: np.ndarray  # (K,) int: views in which enough of the fruit is visible

    def transformed(self, sim: Similarity) -> "Truth":
        return replace(self, centres=sim.apply_points(self.centres), radii=self.radii * sim.scale)


@dataclass
class Source:
    """Where a capture came from and what loading it found, for the stages after it and the run's records."""

    path: str = ""  # the dataset folder
    format: str = ""  # nerfstudio | colmap | synthetic
    model: str | None = None  # colmap: the model folder read
    # nerfstudio's (3, 4) transform from the original COLMAP frame to the input frame, and its scale
    applied_transform: list | None = None
    applied_scale: float | None = None
    image_geometry: dict = field(default_factory=dict)  # per image name: the working size and intrinsics it was read at
    roi: str | None = None  # where a given ROI came from: data.roi | scene.json | row.json (None: found from the views)
    scene: dict | None = None  # scene.json, when the dataset has one
    frame: dict | None = None  # the canonical frame found (orient.Orientation.summary() and roi_floor); None: input
    roi_moved: dict = field(default_factory=dict)  # ROI faces moved out to counted fruit: face -> fruit at it
    row: dict | None = None  # a tree's job of fruitsplat-row: {"layout": row.json, "tree": id}


@dataclass
class Capture:
    """Posed images with fruit masks: what every backend trains on."""

    images: np.ndarray  # (N, H, W, 3) uint8 (0..255), or float32 in [0, 1]; read through image(i) / float_images()
    cameras: Cameras
    names: list[str]  # (N,) image file names relative to the dataset's image folder
    roi: ROI
    masks: np.ndarray | None = None  # (N, H, W) float32 in [0, 1]; None when the dataset has no masks
    truth: Truth | None = None
    fruit: FruitSpec | None = None
    points: np.ndarray | None = None  # (P, 3) sparse SfM points, if any
    # Maps this capture's world frame to the input's world frame (identity unless normalised).
    to_input: Similarity = field(default_factory=Similarity)
    source: Source = field(default_factory=Source)  # where it came from and what loading it found

    def __post_init__(self) -> None:
        n, h, w = self.images.shape[:3]
        if self.images.ndim != 4 or self.images.shape[3] != 3:
            raise ValueError(f"images must be (N, H, W, 3), got {self.images.shape}")
        if self.images.dtype not in (np.uint8, np.float32):
            raise ValueError(f"images must be uint8 or float32, got {self.images.dtype}")
        if len(self.cameras) != n or len(self.names) != n:
            raise ValueError(f"{n} images but {len(self.cameras)} cameras and {len(self.names)} names")
        if (self.cameras.height, self.cameras.width) != (h, w):
            raise ValueError(f"images are {w}x{h} but cameras say {self.cameras.width}x{self.cameras.height}")
        if self.masks is not None and self.masks.shape != (n, h, w):
            raise ValueError(f"masks must be {(n, h, w)}, got {self.masks.shape}")

    def __len__(self) -> int:
        return len(self.images)

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 in [0, 1]: view i's colours."""
        return as_float(self.images[i])

    def float_images(self) -> np.ndarray:
        """(N, H, W, 3) float32 in [0, 1]: a float copy of all views when stored as uint8 (4 bytes a channel)."""
        return as_float(self.images)

    @property
    def height(self) -> int:
        return self.cameras.height

    @property
    def width(self) -> int:
        return self.cameras.width

    def subset(self, idx: Sequence[int] | np.ndarray) -> "Capture":
        idx = np.asarray(idx, dtype=np.int64)
        return replace(
            self,
            images=self.images[idx],
            cameras=self.cameras.subset(idx),
            names=[self.names[i] for i in idx],
            masks=None if self.masks is None else self.masks[idx],
        )

    def downscaled(self, factor: int) -> "Capture":
        """Images and masks resized by 1/factor with area averaging.

        The mask rule matches the image rule: a downscaled mask pixel holds the fraction of its
        footprint that was fruit, so soft edges stay consistent with the colours they were averaged with.
        """
        if factor == 1:
            return self
        if factor < 1 or int(factor) != factor:
            raise ValueError(f"downscale factor must be a positive integer, got {factor}")
        cams = self.cameras.scaled(factor)
        size = (cams.width, cams.height)
        images = np.stack([resize_area(as_float(im), size) for im in self.images])
        masks = None if self.masks is None else np.stack([resize_area(m, size) for m in self.masks])
        return replace(self, images=images, cameras=cams, masks=masks)

    def transformed(self, sim: Similarity) -> "Capture":
        """The same capture expressed in another world frame; `to_input` keeps the way back."""
        return replace(
            self,
            cameras=self.cameras.transformed(sim),
            roi=self.roi.transformed(sim),
            truth=None if self.truth is None else self.truth.transformed(sim),
            fruit=None if self.fruit is None or self.fruit.radius is None
            else replace(self.fruit, radius=self.fruit.radius * sim.scale),
            points=None if self.points is None else sim.apply_points(self.points),
            to_input=self.to_input.compose(sim.inverse()),
        )

    def mask_coverage(self) -> float | None:
        """Mean fraction of fruit pixels over all views, or None without masks."""
        return None if self.masks is None else float(self.masks.mean())


class ViewSelection(str, Enum):
    all = "all"
    first = "first"  # the first n views
    every = "every"  # every k-th view
    random = "random"  # n random views (seeded)


def select_views(n_views: int, mode: str = "all", n: int | None = None, every: int = 1, seed: int = 0) -> np.ndarray:
    """Indices of the views to keep: all | first n | every k-th | random n (sorted, seeded)."""
    mode = ViewSelection(mode)
    if mode == "all":
        return np.arange(n_views)
    if mode == "every":
        if every < 1:
            raise ConfigError(f"data.views.every must be >= 1, got {every}")
        return np.arange(0, n_views, every)
    if n is None or n < 1:
        raise ConfigError(f"data.views.mode={mode.value} needs views.n >= 1, got {n}")
    if n > n_views:
        warnings.warn(f"data.views.n={n} but the dataset has only {n_views} views; using all of them", stacklevel=2)
        n = n_views
    if mode == "first":
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n_views, size=n, replace=False))


def nearest_point_to_axes(cameras: Cameras) -> np.ndarray:
    """Least-squares point closest to all optical axes: where a capture around a tree is looking."""
    d = cameras.forward
    projector = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (N, 3, 3) removes the axis component
    a = projector.sum(0)
    b = np.einsum("nij,nj->i", projector, cameras.centres)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def estimate_roi(cameras: Cameras, points: np.ndarray | None = None, *, camera_fraction: float = 0.5,
                 point_percentile: float = 2.0) -> ROI:
    """A region of interest when the dataset has none.

    With sparse SfM points: the box of their central percentiles, kept to the points nearer to the
    look-at centre than the cameras are (the background is farther). Without: a cube around the
    point the optical axes converge on, `camera_fraction` × the median camera distance in half-size.
    """
    centre = nearest_point_to_axes(cameras)
    radius = float(np.median(np.linalg.norm(cameras.centres - centre, axis=1)))
    if points is not None and len(points) >= 20:
        near = points[np.linalg.norm(points - centre, axis=1) < radius]
        if len(near) >= 20:
            lo = np.percentile(near, point_percentile, axis=0)
            hi = np.percentile(near, 100 - point_percentile, axis=0)
            if np.all(hi > lo):
                return ROI(tuple(lo), tuple(hi))
    half = camera_fraction * radius
    return ROI(tuple(centre - half), tuple(centre + half))
