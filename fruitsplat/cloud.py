"""The fruit point cloud that the exporter hands the counter, and its PLY files (numpy and open3d, no torch)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from fruitsplat.deps import open3d as _open3d
from fruitsplat.frames import Similarity
from fruitsplat.io.images import share_as_umask, write_bytes_atomic


class Fill(str, Enum):
    """What of a fruit an exported cloud holds."""

    surface = "surface"  # a shell (splats, sharp surfaces)
    solid = "solid"  # the inside too (a NeRF's density stays high inside fruit)
    auto = "auto"  # the field's own (Field.fill); as a config value only


@dataclass
class FruitCloud:
    """Fruit-only points in the input world frame."""

    points: np.ndarray  # (M, 3) float64
    colors: np.ndarray  # (M, 3) float32 in [0, 1]
    fruit_prob: np.ndarray  # (M,) float32
    voxel_size: float  # grid spacing the points were sampled at (world units)
    fill: Fill = Fill.surface  # shells or solids: the field's (Field.fill)

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, sim: Similarity) -> "FruitCloud":
        return FruitCloud(sim.apply_points(self.points), self.colors, self.fruit_prob, self.voxel_size * sim.scale,
                          self.fill)


def save_cloud(cloud: FruitCloud, path: str | Path) -> Path:
    """PLY with colours and a `fruit_prob` attribute, written atomically."""
    return save_points(path, cloud.points, cloud.colors, fruit_prob=cloud.fruit_prob)


def save_points(path: str | Path, points: np.ndarray, colors: np.ndarray, **attributes: np.ndarray) -> Path:
    """PLY of points (M, 3) with colours (M, 3) in [0, 1] and any per-point scalar attributes (M,), atomically."""
    o3d = _open3d()

    path = Path(path)
    if len(points) == 0:  # open3d refuses to write an empty cloud; an empty PLY still says "nothing found"
        props = "".join(f"property float {n}\n" for n in ("x", "y", "z", *attributes))
        header = f"ply\nformat ascii 1.0\nelement vertex 0\n{props}property uchar red\nproperty uchar green\n" \
                 "property uchar blue\nend_header\n"
        write_bytes_atomic(path, header.encode())
        return path
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.asarray(points, np.float64).reshape(-1, 3))
    pc.point.colors = o3d.core.Tensor(np.asarray(colors, np.float32).reshape(-1, 3))
    for name, values in attributes.items():
        pc.point[name] = o3d.core.Tensor(np.asarray(values).reshape(-1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".ply")
    os.close(fd)
    try:
        if not o3d.t.io.write_point_cloud(tmp, pc):
            raise OSError(f"{path}: could not write PLY")
        share_as_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_cloud(path: str | Path, voxel_size: float) -> FruitCloud:
    o3d = _open3d()

    pc = o3d.t.io.read_point_cloud(str(path))
    pts = pc.point.positions.numpy().astype(np.float64)
    colors = pc.point.colors.numpy().astype(np.float32) if "colors" in pc.point else np.zeros((len(pts), 3), np.float32)
    if colors.max(initial=0) > 1:
        colors = colors / 255.0
    prob = pc.point.fruit_prob.numpy().ravel() if "fruit_prob" in pc.point else np.ones(len(pts), np.float32)
    return FruitCloud(pts, colors, prob.astype(np.float32), voxel_size)
