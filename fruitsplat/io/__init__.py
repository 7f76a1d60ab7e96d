"""Dataset I/O: folders on disk (FruitNeRF/nerfstudio layout, COLMAP models, unposed photos) -> Capture."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Callable

from fruitsplat.capture import Capture, select_views
from fruitsplat.errors import DatasetError
from fruitsplat.io.colmap import find_model_dir, read_colmap
from fruitsplat.io.nerfstudio import TRANSFORMS, LoadOptions, read_nerfstudio, write_nerfstudio
from fruitsplat.io.sfm import SfMOptions, run_sfm
from fruitsplat.io.video import extract_frames, is_video

__all__ = ["LoadOptions", "READERS", "SfMOptions", "load_capture", "register_reader", "read_colmap", "read_nerfstudio", "run_sfm",
           "write_nerfstudio"]
log = logging.getLogger(__name__)


READERS: dict[str, Callable[..., Capture]] = {}


def register_reader(kind: str):
    """Function decorator: the reader of `data.kind=<kind>`, (data config, scene, cameras, render, mask_dir, names)
    -> Capture (`names`: only these views, or None for all)."""

    def add(read: Callable[..., Capture]) -> Callable[..., Capture]:
        READERS[kind] = read
        return read

    return add


MIN_VIEWS = 2  # a point in 3D needs two views; fewer leave a fit nothing to triangulate or place a ROI by


def load_capture(data, scene=None, cameras=None, render=None, mask_dir: Path | None = None,
                 names: list[str] | None = None) -> Capture:
    """Load the dataset a `data` config (conf/data/*.yaml, `fruitsplat.io.config`) points at, with the reader its
    `kind` names, and keep the configured views. `mask_dir`: masks kept outside the dataset, for
    data.resolution=auto to measure; `names`: read only these views (a row's tree job)."""
    read = READERS.get(data.kind)
    if read is None:
        raise DatasetError(f"data.kind={data.kind!r}: no such reader; registered: {', '.join(sorted(READERS))}")
    capture = read(data, scene, cameras, render, mask_dir, names)
    views = data.views
    idx = select_views(len(capture), views.mode, views.n, views.every, views.seed)
    if len(idx) < MIN_VIEWS:
        chosen = "" if len(idx) == len(capture) else f" of its {len(capture)} (data.views keeps {len(idx)})"
        raise DatasetError(f"{getattr(data, 'path', None) or data.kind}: {len(idx)} view{'s' * (len(idx) != 1)}"
                           f"{chosen}; a fit needs at least {MIN_VIEWS} photos of the tree from different places")
    return capture if len(idx) == len(capture) else capture.subset(idx)


def _root(data) -> Path:
    root = Path(data.path).expanduser()
    if not root.exists():
        raise DatasetError(f"data.path={root}: folder not found")
    return root


@register_reader("folder")
def _read_folder(data, scene, cameras, render, mask_dir, names=None) -> Capture:
    """A FruitNeRF/nerfstudio folder (transforms.json)."""
    if is_video(Path(data.path).expanduser()):
        raise DatasetError(f"data.path={data.path}: a video has no poses; use data=colmap, which picks its frames and "
                           "runs SfM on them")
    return read_nerfstudio(_root(data), data, mask_dir=mask_dir, names=names)


def _sfm_outdated(root: Path, sfm, say: bool = True) -> bool:
    """Whether the transforms.json that SfM wrote in `root` was made from other photos or settings than these
    (a warning says which file SfM then replaces; a transforms.json not written by SfM is the user's, and kept)."""
    from fruitsplat.io.nerfstudio import load_json
    from fruitsplat.io.sfm import sfm_fingerprint

    recorded = (load_json(root / TRANSFORMS).get("sfm") or {}).get("fingerprint")
    if recorded is None or not (root / "images").is_dir() or not sfm.run:
        return False
    if recorded == sfm_fingerprint(root / "images", sfm):
        return False
    if say:
        warnings.warn(f"{root / TRANSFORMS}: SfM made it from other photos or data.sfm settings than these; "
                      "running SfM again (the earlier model is kept in sfm_previous/)", stacklevel=3)
    return True


@register_reader("colmap")
def _read_colmap_folder(data, scene, cameras, render, mask_dir, names=None) -> Capture:
    """A COLMAP model, or unposed photos (or a video's frames) for which SfM runs first (and writes transforms.json for
    the next run)."""
    root = _root(data)
    if is_video(root):
        root = extract_frames(root, data.video)
    outdated = (root / TRANSFORMS).is_file() and _sfm_outdated(root, data.sfm)  # then sparse/0 is as old
    if (root / TRANSFORMS).is_file() and not outdated:
        log.info("%s: using %s (SfM or a previous run wrote it)", root, TRANSFORMS)
        return read_nerfstudio(root, data, mask_dir=mask_dir, names=names)
    if not outdated and find_model_dir(root) is not None:
        return read_colmap(root, data, mask_dir=mask_dir, names=names)
    if not data.sfm.run:
        raise DatasetError(f"{root}: no transforms.json and no COLMAP model, and data.sfm.run is false")
    from fruitsplat.cache import entry_lock

    with entry_lock(root / TRANSFORMS, "SfM"):  # two jobs on one photo folder run SfM once
        if not (root / TRANSFORMS).is_file() or _sfm_outdated(root, data.sfm, say=False):
            report = run_sfm(root, data.sfm)
            print(f"SfM: registered {report.n_registered}/{report.n_images} images, {report.n_points} points, "
                  f"{report.seconds:.1f} s -> {report.model_dir}")
    return read_nerfstudio(root, data, mask_dir=mask_dir, names=names)


@register_reader("synthetic")
def _read_synthetic(data, scene, cameras, render, mask_dir, names=None) -> Capture:
    """The dataset of the `scene`, `cameras` and `render` params (fruitsplat.synth.config), generated into
    `data.cache_dir` on first use, then read like any folder."""
    from fruitsplat.synth.dataset import cached

    if scene is None or cameras is None or render is None:
        raise DatasetError("data.kind=synthetic needs the scene, cameras and render configs")
    capture = read_nerfstudio(cached(scene, cameras, render, data.cache_dir), data, mask_dir=mask_dir, names=names)
    capture.source.format = "synthetic"
    return capture
