"""Dataset I/O: folders on disk (FruitNeRF/nerfstudio layout, COLMAP models, unposed photos) -> Capture."""

from __future__ import annotations

import logging
from pathlib import Path

from fruitsplat.capture import Capture, select_views
from fruitsplat.errors import DatasetError
from fruitsplat.io.colmap import find_model_dir, read_colmap
from fruitsplat.io.nerfstudio import TRANSFORMS, LoadOptions, read_nerfstudio, write_nerfstudio
from fruitsplat.io.sfm import SfMOptions, run_sfm

__all__ = ["LoadOptions", "SfMOptions", "load_capture", "read_colmap", "read_nerfstudio", "run_sfm",
           "write_nerfstudio"]
log = logging.getLogger(__name__)


def load_capture(data, scene=None, cameras=None, render=None, mask_dir: Path | None = None) -> Capture:
    """Load the dataset a `data` config (conf/data/*.yaml, or `fruitsplat.config.DataConfig`) points at.

    data.kind=synthetic generates (or reuses from `data.cache_dir`) the dataset of the `scene`,
    `cameras` and `render` params (fruitsplat.synth.config) and then reads it like any folder.
    `mask_dir`: masks kept outside the dataset, for data.resolution=auto to measure.
    """
    if data.kind == "synthetic":
        from fruitsplat.synth.dataset import cached

        if scene is None or cameras is None or render is None:
            raise DatasetError("data.kind=synthetic needs the scene, cameras and render configs")
        root = cached(scene, cameras, render, data.cache_dir)
    else:
        root = Path(data.path).expanduser()
    if not root.exists():
        raise DatasetError(f"data.path={root}: folder not found")
    if data.kind in ("folder", "synthetic"):
        capture = read_nerfstudio(root, data, mask_dir=mask_dir)
    elif data.kind == "colmap":
        if (root / TRANSFORMS).is_file():
            log.info("%s: using %s (SfM or a previous run wrote it)", root, TRANSFORMS)
            capture = read_nerfstudio(root, data, mask_dir=mask_dir)
        elif find_model_dir(root) is not None:
            capture = read_colmap(root, data, mask_dir=mask_dir)
        elif data.sfm.run:
            report = run_sfm(root, data.sfm)
            print(f"SfM: registered {report.n_registered}/{report.n_images} images, {report.n_points} points, "
                  f"{report.seconds:.1f} s -> {report.model_dir}")
            capture = read_nerfstudio(root, data, mask_dir=mask_dir)
        else:
            raise DatasetError(f"{root}: no transforms.json and no COLMAP model, and data.sfm.run is false")
    else:
        raise DatasetError(f"data.kind must be 'folder', 'colmap' or 'synthetic', got {data.kind!r}")
    if data.kind == "synthetic":
        capture.source["format"] = "synthetic"
    views = data.views
    idx = select_views(len(capture), views.mode, views.n, views.every, views.seed)
    return capture if len(idx) == len(capture) else capture.subset(idx)
