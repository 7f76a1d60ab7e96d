"""Scene, camera and render params -> a dataset folder in the FruitNeRF layout with ground truth, cached by config.

Besides the foundation's layout (transforms.json, images/, semantics/) it writes instances/ (16-bit
PNG, fruit id + 1, 0 elsewhere), depths/ (16-bit PNG, millimetres along the optical axis, the
nerfstudio depth convention), sparse_pc.ply (a simulated SfM cloud, nerfstudio's `ply_file_path`),
fruits.json, scene.json and contact_sheet.png. Generation happens in
a temporary folder renamed into place at the end, so a dataset folder is always complete.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from fruitsplat.capture import Capture, FruitSpec
from fruitsplat.cloud import save_points
from fruitsplat.errors import DatasetError
from fruitsplat.io.images import plain, write_bytes_atomic, write_image, write_json
from fruitsplat.io.nerfstudio import FRUITS, SCENE, TRANSFORMS, write_nerfstudio
from fruitsplat.synth.cameras import place_cameras, walk_row
from fruitsplat.synth.config import CameraParams, Placement, RenderParams, SceneParams
from fruitsplat.synth.render import Renderer
from fruitsplat.synth.row import build_row
from fruitsplat.synth.scene import MAIN_TREE, Scene, build_scene
from fruitsplat.synth.sparse import simulated_sfm

GENERATOR_VERSION = 5  # bump when the generator's output changes for the same config
DEPTH_SCALE = 1e-3  # metres per depth-PNG unit
CONTACT_SHEET = "contact_sheet.png"
TRUE_CAMERAS = "cameras_true.json"  # render=photo: the truth a loader must not see
TRUE_SCENE = "scene_true.json"
TRUE_ROW = "row_true.json"  # a row's trunks and true cells: the truth a loader must not see
SPARSE = "sparse_pc.ply"
CONTACT_SHEET_VIEWS = 4  # views shown in contact_sheet.png
# the simulated SfM cloud: surface points seen by several depth maps, with a feature matcher's reprojection error
SPARSE_NOISE_PX = 0.5
SPARSE_MIN_VIEWS = 2  # a point needs two views to be triangulated
SPARSE_DEPTH_TOLERANCE = 0.01  # relative depth agreement that counts as "seen"


def params_dict(scene: SceneParams, cameras: CameraParams, render: RenderParams) -> dict:
    out = plain({"version": GENERATOR_VERSION, "scene": scene, "cameras": cameras, "render": render})
    if not render.photo.enabled:  # datasets made before photos existed keep their cache keys
        del out["render"]["photo"]
    return out


def cache_key(scene: SceneParams, cameras: CameraParams, render: RenderParams) -> str:
    """The dataset cache key: the params and the generator's code (an edit to it may change every pixel)."""
    from fruitsplat.cache import code_version, digest

    return digest(params_dict(scene, cameras, render), code_version("fruitsplat.synth"))[:12]


@dataclass
class SynthReport:
    path: Path
    n_fruit_truth: int  # on the tree and in the ROI
    n_distractors: int  # fallen or on the neighbour tree
    visible_3plus: float  # share of truth fruit seen (>= min_visible_pixels) in at least 3 views
    mean_fruit_px: float  # mean visible pixels per seen truth fruit and view
    render_seconds: float
    reused: bool = False


def _write_png16(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image.astype(np.uint16))
    if not ok:
        raise OSError(f"{path}: could not encode PNG")
    write_bytes_atomic(path, buf.tobytes())


def contact_sheet(images: np.ndarray, masks: np.ndarray, n: int) -> np.ndarray:
    """Top row: n views; bottom row: the same views with the fruit mask tinted. (2H, nW, 3) float."""
    idx = np.linspace(0, len(images) - 1, min(n, len(images))).round().astype(int)
    top = np.concatenate(list(images[idx]), axis=1)
    tint = images[idx] * 0.35 + masks[idx, ..., None] * np.array([1.0, 0.9, 0.0]) * 0.65
    return np.concatenate([top, np.concatenate(list(tint), axis=1)], axis=0)


def generate(scene_p: SceneParams, camera_p: CameraParams, render_p: RenderParams, out: str | Path,
             overwrite: bool = False, progress: bool = True) -> SynthReport:
    """Generate the dataset into `out` (refuses to replace an existing one unless `overwrite`)."""
    out = Path(out)
    check_output_folder(out, overwrite)
    start = time.perf_counter()
    scene = build_row(scene_p) if scene_p.row.trees > 0 else build_scene(scene_p)
    photo = render_p.photo
    if photo.enabled:
        camera_p = replace(camera_p, resolution=photo.width, aspect=photo.width / photo.height)
    cams = scene_cameras(camera_p, scene)
    renderer = Renderer(scene, render_p)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    if photo.enabled:
        return _generate_photos(scene, cams, renderer, scene_p, camera_p, render_p, tmp, out, overwrite, progress, start)
    n = len(cams)
    images = np.empty((n, cams.height, cams.width, 3), np.float32)
    masks = np.empty((n, cams.height, cams.width), np.float32)
    depths = np.empty((n, cams.height, cams.width), np.float32)
    pixels = np.zeros((n, len(scene.fruit)), np.int64)  # visible pixels per view and fruit
    names = [f"view_{i:04d}.png" for i in range(n)]
    for i in tqdm(range(n), desc=f"render {scene_p.fruit.name}", unit="view", disable=not progress):
        view = renderer.render(cams, i)
        images[i], masks[i], depths[i] = view.rgb, view.mask, view.depth
        ids = view.instance[view.instance >= 0]
        pixels[i] = np.bincount(ids, minlength=len(scene.fruit))
        _write_png16(tmp / "instances" / names[i], view.instance + 1)
        _write_png16(tmp / "depths" / names[i], np.clip(np.rint(view.depth / DEPTH_SCALE), 0, 65535))
    render_seconds = time.perf_counter() - start

    fr = scene.fruit
    in_roi = scene.roi.contains(fr.centres)
    n_views = (pixels >= render_p.min_visible_pixels).sum(0)
    f = scene_p.fruit
    capture = Capture(images=images, cameras=cams, names=names, roi=scene.roi, masks=masks,
                      fruit=FruitSpec(f.name, f.shape.value if isinstance(f.shape, Enum) else f.shape,
                                      f.radius, tuple(f.axes)))
    frame_extras = [{"depth_file_path": f"depths/{nm}", "instance_path": f"instances/{nm}"} for nm in names]
    extra = {"depth_unit_scale_factor": DEPTH_SCALE}
    if render_p.sparse_points > 0:
        points = simulated_sfm(cams, depths, render_p.sparse_points, SPARSE_NOISE_PX, SPARSE_MIN_VIEWS,
                               SPARSE_DEPTH_TOLERANCE, np.random.default_rng(scene_p.seed))
        save_points(tmp / SPARSE, points, np.full((len(points), 3), 0.5, np.float32))
        extra["ply_file_path"] = SPARSE
    write_nerfstudio(capture, tmp, extra=extra, frame_extras=frame_extras)
    write_json(tmp / FRUITS, fruit_records(scene, in_roi, n_views, f.name))
    write_json(tmp / SCENE, scene_record(scene, scene_p, camera_p, render_p))
    if scene.trunks is not None:
        write_json(tmp / TRUE_ROW, row_record(scene))
    write_image(tmp / CONTACT_SHEET, contact_sheet(images, masks, CONTACT_SHEET_VIEWS))
    _move_into_place(tmp, out)
    return _report(scene, in_roi, n_views, pixels, out, render_seconds)


def scene_cameras(p: CameraParams, scene: Scene):
    """The cameras of `cameras.placement` for this scene: around its tree, or walking its row."""
    if Placement(p.placement) is not Placement.row_walk:
        return place_cameras(p, scene.crown_centre, scene.crown_radii)
    if scene.trunks is None:
        raise DatasetError("cameras.placement=row_walk needs a row of trees: a scene with row.trees > 0 "
                           "(e.g. scene=row_apple)")
    top = float(scene.crown_centre[2] + scene.crown_radii[2])
    return walk_row(p, scene.trunks, top, scene.params.row.spacing)


def _tree_label(scene: Scene, tree: int) -> int | str:
    """A fruit's `tree` in fruits.json: a row's tree id (0, 1, ... along x), else main; neighbour for the rest."""
    if scene.trunks is not None:
        return tree if tree >= 0 else "neighbour"
    return "main" if tree == MAIN_TREE else "neighbour"


def row_record(scene: Scene) -> dict:
    """row_true.json: a row's trunk bases and true cells (halfway between trunks) along its axis, x."""
    from fruitsplat.synth.row import true_cells

    return {"axis": [1.0, 0.0, 0.0], "trunks": scene.trunks.round(6).tolist(),
            "cells": true_cells(scene.trunks, scene.params.row.spacing).round(6).tolist(), "roi": scene.roi.to_list(),
            "note": "the row's true layout, world frame, metres; a tree's true count is the fruit on a tree whose "
                    "centre lies in its cell; no loader reads this file"}


def fruit_records(scene: Scene, in_roi: np.ndarray, n_views: np.ndarray, name: str) -> dict:
    """fruits.json content: every fruit of the scene with its pose, size and where it counts."""
    fr = scene.fruit
    return {"fruits": [
        {"id": k, "centre": fr.centres[k].round(6).tolist(), "radii": fr.radii[k].round(6).tolist(),
         "rotation": fr.rotations[k].round(6).tolist(), "type": name, "on_tree": bool(fr.on_tree[k]),
         "tree": _tree_label(scene, int(fr.tree[k])), "in_roi": bool(in_roi[k]),
         "n_views": int(n_views[k])}
        for k in range(len(fr))
    ]}


def scene_record(scene: Scene, scene_p: SceneParams, camera_p: CameraParams, render_p: RenderParams) -> dict:
    """scene.json content: the generator's params, the ROI and the fruit spec."""
    f = scene_p.fruit
    shape = f.shape.value if isinstance(f.shape, Enum) else f.shape
    record = {"generator": "fruitsplat.synth", **params_dict(scene_p, camera_p, render_p), "seed": scene_p.seed,
              "roi": scene.roi.to_list(), "fruit": {"name": f.name, "shape": shape, "radius": f.radius,
                                                    "axes": list(f.axes)}}
    if scene.trunks is not None:  # a row's layout is for the pipeline to find (row_true.json holds it)
        del record["roi"]
    return record


def written_by_us(folder: Path) -> bool:
    """Whether `folder` holds a dataset this generator wrote (its scene record says so)."""
    for name in (SCENE, TRUE_SCENE):
        try:
            return json.loads((folder / name).read_text()).get("generator") == "fruitsplat.synth"
        except (OSError, ValueError, AttributeError):
            continue
    return False


def check_output_folder(out: Path, overwrite: bool) -> None:
    """Refuse an output folder whose replacement would lose anything but a dataset of ours: `overwrite` replaces
    only a folder this generator wrote, never one holding the working directory; a folder of anything else is
    never touched."""
    if not out.exists():
        return
    if not out.is_dir():
        raise DatasetError(f"out={out}: a file is there, not a folder")
    if not any(out.iterdir()):
        return
    if not written_by_us(out):
        raise DatasetError(f"out={out}: the folder holds files that are not a fruitsplat-synth dataset; "
                           "give an empty or new folder")
    if not overwrite:
        raise DatasetError(f"out={out}: a dataset exists already; pass overwrite=true to replace it")
    cwd = Path.cwd().resolve()
    if out.resolve() == cwd or out.resolve() in cwd.parents:
        raise DatasetError(f"out={out}: holds the working directory; overwrite refuses to replace it")


def _move_into_place(tmp: Path, out: Path) -> None:
    """tmp -> out; an old dataset at `out` (checked by check_output_folder) is moved aside first and deleted only
    once the new one is in place, so a failure leaves one complete dataset there (a rename replaces an empty
    folder by itself)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.is_dir() and any(out.iterdir()):
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists():
            os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _generate_photos(scene: Scene, cams, renderer: Renderer, scene_p: SceneParams, camera_p: CameraParams,
                     render_p: RenderParams, tmp: Path, out: Path, overwrite: bool, progress: bool,
                     start: float) -> SynthReport:
    """render=photo: images/*.jpg and semantics/*.png only, as photos and their masks would come; the truth
    goes where no loader looks (fruits.json, cameras_true.json, scene_true.json), so SfM has to find the rest."""
    from fruitsplat.frames import opencv_to_opengl_c2w
    from fruitsplat.io.images import write_mask
    from fruitsplat.synth.photo import Photographer

    photographer = Photographer(render_p.photo, cams, camera_p.focal_mm)
    names = [f"view_{i:04d}" for i in range(len(cams))]
    pixels = np.zeros((len(cams), len(scene.fruit)), np.int64)
    small, small_masks, frames = [], [], []
    for i in tqdm(range(len(cams)), desc=f"photograph {scene_p.fruit.name}", unit="photo", disable=not progress):
        view = renderer.render(cams, i)
        ids = view.instance[view.instance >= 0]
        pixels[i] = np.bincount(ids, minlength=len(scene.fruit))
        data, mask, orientation = photographer.shoot(i, view.rgb, view.mask)
        write_bytes_atomic(tmp / "images" / f"{names[i]}.jpg", data)
        write_mask(tmp / "semantics" / f"{names[i]}.png", mask)
        frames.append({"file_path": f"images/{names[i]}.jpg", "exif_orientation": orientation,
                       "transform_matrix": opencv_to_opengl_c2w(cams.c2w[i]).tolist()})
        if i < CONTACT_SHEET_VIEWS:
            size = (256, round(256 * cams.height / cams.width))
            small.append(cv2.resize(view.rgb, size, interpolation=cv2.INTER_AREA))
            small_masks.append(cv2.resize(view.mask, size, interpolation=cv2.INTER_AREA))
    in_roi = scene.roi.contains(scene.fruit.centres)
    n_views = (pixels >= render_p.min_visible_pixels).sum(0)
    write_json(tmp / FRUITS, fruit_records(scene, in_roi, n_views, scene_p.fruit.name))
    write_json(tmp / TRUE_CAMERAS, {
        "camera_model": "OPENCV", "w": cams.width, "h": cams.height, "fl_x": float(cams.fx[0]), "fl_y": float(cams.fy[0]),
        "cx": float(cams.cx[0]), "cy": float(cams.cy[0]), "k1": render_p.photo.k1, "frames": frames,
        "note": "the true cameras (OpenGL camera-to-world, metres); no loader reads this file"})
    write_json(tmp / TRUE_SCENE, scene_record(scene, scene_p, camera_p, render_p))
    if scene.trunks is not None:
        write_json(tmp / TRUE_ROW, row_record(scene))
    write_image(tmp / CONTACT_SHEET, contact_sheet(np.stack(small), np.stack(small_masks), len(small)))
    _move_into_place(tmp, out)
    return _report(scene, in_roi, n_views, pixels, out, time.perf_counter() - start)


def _report(scene: Scene, in_roi, n_views, pixels, path: Path, seconds: float, reused=False) -> SynthReport:
    truth = scene.fruit.on_tree & in_roi
    seen = pixels[:, truth]
    seen_px = seen[seen > 0]
    return SynthReport(path, int(truth.sum()), int((~truth).sum()), float((n_views[truth] >= 3).mean()),
                       float(seen_px.mean()) if seen_px.size else 0.0, seconds, reused)


def cached(scene_p: SceneParams, camera_p: CameraParams, render_p: RenderParams, cache_dir: str | Path,
           progress: bool = True) -> Path:
    """The dataset for this config under `cache_dir`, generated on first use and reused afterwards."""
    key = cache_key(scene_p, camera_p, render_p)
    out = Path(cache_dir).expanduser() / f"{scene_p.fruit.name}-seed{scene_p.seed}-{key}"
    if (out / TRANSFORMS).is_file():
        return out
    from fruitsplat.cache import entry_lock

    with entry_lock(out, "synthetic dataset"):  # a parallel sweep generates each dataset once
        if not (out / TRANSFORMS).is_file():
            generate(scene_p, camera_p, render_p, out, overwrite=False, progress=progress)
    return out
