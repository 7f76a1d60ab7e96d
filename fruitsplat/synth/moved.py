"""A dataset folder + a similarity -> a copy of it in another frame, the way SfM would hand it over.

Poses (transforms.json), sparse points (sparse_pc.ply) and the truth (fruits.json) are moved; scene.json
(the ROI, the fruit radius and z-up metres) is left behind, since SfM knows none of them. Images and
masks are copied unchanged. Used to check that a count does not depend on the frame a dataset comes in.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from fruitsplat.deps import open3d as _open3d
from fruitsplat.frames import Similarity, opencv_to_opengl_c2w, opengl_to_opencv_c2w
from fruitsplat.io.images import write_json

IMAGE_FOLDERS = ("images", "semantics", "instances", "depths")


def moved_dataset(src: str | Path, dst: str | Path, sim: Similarity) -> Path:
    """Write `src` (FruitNeRF layout) moved by `sim` into `dst`; returns dst."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for name in IMAGE_FOLDERS:
        if (src / name).is_dir():
            shutil.copytree(src / name, dst / name, dirs_exist_ok=True)
    meta = json.loads((src / "transforms.json").read_text())
    for frame in meta["frames"]:
        c2w = opengl_to_opencv_c2w(np.asarray(frame["transform_matrix"], dtype=np.float64))
        frame["transform_matrix"] = opencv_to_opengl_c2w(sim.apply_c2w(c2w)).tolist()
        frame.pop("depth_file_path", None)  # depths are in the old units
    meta.pop("depth_unit_scale_factor", None)
    if meta.get("ply_file_path") and (src / meta["ply_file_path"]).is_file():
        o3d = _open3d()
        cloud = o3d.io.read_point_cloud(str(src / meta["ply_file_path"]))
        cloud.points = o3d.utility.Vector3dVector(sim.apply_points(np.asarray(cloud.points)))
        o3d.io.write_point_cloud(str(dst / meta["ply_file_path"]), cloud)
    if (src / "fruits.json").is_file():
        fruits = json.loads((src / "fruits.json").read_text())
        for f in fruits["fruits"]:
            f["centre"] = sim.apply_points(np.asarray(f["centre"], dtype=np.float64)).tolist()
            f["radii"] = (np.asarray(f["radii"], dtype=np.float64) * sim.scale).tolist()
        write_json(dst / "fruits.json", fruits)
    write_json(dst / "transforms.json", meta)
    return dst
