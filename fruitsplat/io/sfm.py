"""Unposed photos in `folder/images/` -> pycolmap SfM on CPU -> `sparse/0/`, `sparse_pc.ply` and `transforms.json`.

The result is written in the FruitNeRF/nerfstudio layout (transforms.json last), so the next run
reads it directly and skips SfM.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import List, Optional

import numpy as np

from fruitsplat.deps import open3d as _open3d
from fruitsplat.errors import DatasetError, SfMError
from fruitsplat.io.colmap import SPARSE_PLY, sparse_points, transforms_from_reconstruction
from fruitsplat.io.images import write_json
from fruitsplat.io.nerfstudio import TRANSFORMS

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


class Matcher(str, Enum):
    exhaustive = "exhaustive"  # every pair; fine up to a few hundred images
    sequential = "sequential"  # neighbours in file order (video frames, a walk around the tree)


@dataclass
class SfMOptions:
    """Mirrors `data.sfm` in conf/data/colmap.yaml."""

    matcher: Matcher = Matcher.exhaustive
    sequential_overlap: int = 10  # neighbours matched per image with the sequential matcher
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP model to estimate when intrinsics are unknown
    single_camera: bool = True  # one camera for all photos (one device, fixed zoom)
    intrinsics: Optional[List[float]] = None  # known [fx, fy, cx, cy] in pixels: PINHOLE, kept fixed
    max_image_size: int = 1600  # pixels; larger images are downscaled for feature extraction
    max_num_features: int = 8192
    min_registered_fraction: float = 0.8  # fail below this fraction of registered images
    seed: int = 0
    num_threads: int = -1  # -1: all cores


@dataclass
class SfMReport:
    n_images: int
    n_registered: int
    n_points: int
    seconds: float
    model_dir: Path


def list_images(image_dir: Path) -> list[str]:
    if not image_dir.is_dir():
        raise DatasetError(f"{image_dir}: folder not found; SfM needs the photos in images/")
    names = sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(names) < 3:
        raise DatasetError(f"{image_dir}: found {len(names)} images (png/jpg); SfM needs at least 3")
    return names


def run_sfm(folder: str | Path, opts: SfMOptions | None = None) -> SfMReport:
    """Reconstruct camera poses for `folder/images/` and write the dataset files next to them."""
    import pycolmap

    opts = opts or SfMOptions()
    root = Path(folder)
    image_dir = root / "images"
    names = list_images(image_dir)
    matcher = Matcher(opts.matcher)
    work = root / ".sfm_work"
    shutil.rmtree(work, ignore_errors=True)  # a previous, interrupted run left a half-filled database
    work.mkdir(parents=True)
    database = work / "database.db"
    start = time.perf_counter()

    reader = pycolmap.ImageReaderOptions()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.sift.max_num_features = opts.max_num_features
    extraction.num_threads = opts.num_threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = opts.seed
    mapping.num_threads = opts.num_threads
    if opts.intrinsics is not None:
        if len(opts.intrinsics) != 4:
            raise ValueError(f"data.sfm.intrinsics must be [fx, fy, cx, cy], got {list(opts.intrinsics)}")
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(str(float(x)) for x in opts.intrinsics)
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_principal_point = False
        mapping.ba_refine_extra_params = False
    else:
        reader.camera_model = opts.camera_model
    mode = pycolmap.CameraMode.SINGLE if opts.single_camera else pycolmap.CameraMode.AUTO

    log.info("SfM: extracting SIFT features from %d images", len(names))
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=mode, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    log.info("SfM: %s matching", matcher.value)
    if matcher is Matcher.sequential:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.sequential_overlap
        pycolmap.match_sequential(database, pairing_options=pairing, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    log.info("SfM: incremental mapping")
    models = pycolmap.incremental_mapping(database, image_dir, work / "sparse", options=mapping)
    n_registered = max((m.num_reg_images() for m in models.values()), default=0)
    seconds = time.perf_counter() - start
    needed = opts.min_registered_fraction * len(names)
    if n_registered < needed or not models:
        raise SfMError(
            f"{root}: SfM registered {n_registered} of {len(names)} images in its largest model "
            f"({len(models)} models), below data.sfm.min_registered_fraction={opts.min_registered_fraction} "
            f"(needs {int(np.ceil(needed))}). More overlap between photos, more texture, or "
            "data.sfm.matcher=exhaustive usually help."
        )
    rec = max(models.values(), key=lambda m: m.num_reg_images())

    model_dir = root / "sparse" / "0"
    staging = work / "best"
    staging.mkdir()
    rec.write(str(staging))
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    staging.rename(model_dir)

    o3d = _open3d()

    points = sparse_points(rec)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    o3d.io.write_point_cloud(str(root / SPARSE_PLY), cloud)
    meta = transforms_from_reconstruction(rec, model_dir)
    meta["colmap_model"] = str(model_dir.relative_to(root))
    meta["ply_file_path"] = SPARSE_PLY
    meta["sfm"] = {"n_images": len(names), "n_registered": n_registered, "seconds": round(seconds, 2),
                   "matcher": matcher.value}
    write_json(root / TRANSFORMS, meta)
    shutil.rmtree(work, ignore_errors=True)
    log.info("SfM: registered %d/%d images, %d points, %.1f s", n_registered, len(names), len(points), seconds)
    return SfMReport(len(names), n_registered, len(points), seconds, model_dir)
