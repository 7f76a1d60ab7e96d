"""FruitNeRF / nerfstudio dataset folder (transforms.json, images/, semantics/, images_2/, ...) <-> Capture.

World frame: the frame of the poses in transforms.json, as written. nerfstudio's `applied_transform`
(3x4, from the original COLMAP frame to this one) and `applied_scale` are kept in `Capture.source`
and written back unchanged; `source_frame()` gives the similarity that maps our world frame back to
that original frame. transforms.json is written last, so a folder without it is an unfinished write.
"""

from __future__ import annotations

import json
import os
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, List, Optional, Sequence

import cv2
import numpy as np

from fruitsplat.capture import (ROI, Cameras, Capture, FruitSpec, Source, Truth, estimate_roi, nearest_point_to_axes,
                                resize_area)
from fruitsplat.deps import open3d as _open3d
from fruitsplat.domains import at_least, finite, knob, long_side, roi_box
from fruitsplat.errors import DatasetError
from fruitsplat.frames import Similarity, check_rigid, opencv_to_opengl_c2w, opengl_to_opencv_c2w
from fruitsplat.orient import FrameMode, FrameOptions, place, roi_floor
from fruitsplat.io.resolution import AUTO, ResolutionOptions, fitted_size, parse_resolution, working_long_side
from fruitsplat.io.images import (
    MASK_SUFFIXES,
    _imread,
    match_mask_size,
    read_image_u8,
    read_mask,
    undistort,
    write_image,
    write_json,
    write_mask,
)

TRANSFORMS = "transforms.json"
FRUITS = "fruits.json"
SCENE = "scene.json"
PINHOLE_MODELS = {"PINHOLE", "SIMPLE_PINHOLE"}
DISTORTED_MODELS = {"OPENCV", "OPENCV_FISHEYE"}
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass
class LoadOptions:
    """How to turn a dataset folder into a Capture (mirrors `conf/data/*.yaml`)."""

    downscale: int = knob(1, at_least(1))  # use images_<d>/ when present, else resize on load
    # long side of the working images in pixels, "auto" (from the fruit masks) or null
    resolution: Optional[str] = knob(None, long_side)
    resolution_auto: ResolutionOptions = field(default_factory=ResolutionOptions)
    undistort: bool = True  # False: refuse distorted cameras instead of undistorting them
    masks: bool = True  # False: ignore semantics/ even when present
    roi: Optional[List[float]] = knob(None, roi_box, items=finite("finite coordinates"))  # overrides everything
    frame: FrameOptions = field(default_factory=FrameOptions)  # the canonical frame and the ROI found in it


def load_json(path: Path) -> dict[str, Any]:
    """A JSON object from a dataset file; a missing, empty or malformed file is one clear DatasetError."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found; expected a nerfstudio/FruitNeRF {path.name}")
    text = path.read_text()
    if not text.strip():
        raise DatasetError(f"{path}: file is empty; expected a JSON object with 'frames'")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def _number(value, where: str, key: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: '{key}' is {value!r}; expected a number") from None


def _intrinsic(frame: dict, meta: dict, key: str, where: str, fallback: str | None = None) -> float:
    for source in (frame, meta):
        if key in source:
            return _number(source[key], where, key)
        if fallback and fallback in source:
            return _number(source[fallback], where, fallback)
    raise DatasetError(f"{where}: missing intrinsic '{key}' (neither in the frame nor at the top level)")


# A pre-downscaled copy (images_2/...) rounds each side on its own: its aspect can differ from the full image's by
# one pixel in either side, far less than this, which a copy of another image shape exceeds.
ASPECT_TOLERANCE = 0.02


def check_intrinsics(where: str, w: float, h: float, fx: float, fy: float, cx: float, cy: float,
                     dist: dict[str, float]) -> None:
    """One camera's intrinsics as transforms.json gives them (pixels): a size of at least one pixel, positive
    finite focal lengths, a principal point inside the image and finite distortion, or a DatasetError."""
    values = {"w": w, "h": h, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, **dist}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise DatasetError(f"{where}: {', '.join(f'{k}={values[k]}' for k in bad)}; expected finite numbers")
    if w < 1 or h < 1:
        raise DatasetError(f"{where}: image size w={w}, h={h}; expected at least 1 pixel each")
    if fx <= 0 or fy <= 0:
        raise DatasetError(f"{where}: focal length fl_x={fx}, fl_y={fy}; expected pixels > 0")
    if not (0 < cx < w and 0 < cy < h):
        raise DatasetError(f"{where}: principal point cx={cx}, cy={cy} lies outside the {w:g}x{h:g} image")


def check_distinct_views(where, files: list[str], c2w: np.ndarray, names: list[str] | None = None,
                         mask_files: list[str] | None = None) -> None:
    """Each image once and each pose once: a frame listed twice would sit in training and in the held-out views
    at the same time, and cameras that all share one pose leave nothing to triangulate or to place the ROI by.
    Each image's name (what masks, mask caches and instance maps are looked up by) and each mask file once too:
    left/0001.jpg and right/0001.jpg would otherwise share one mask."""
    advice = "expected one per image (give the images distinct names in one folder, or each frame a semantic_path)"
    for what, values, expected in (("image", files, "expected each image once"), ("image name", names, advice),
                                   ("mask file", mask_files, advice)):
        seen: dict[str, int] = {}
        for i, value in enumerate(values or []):
            key = os.path.normpath(value) if value else value
            if key and key in seen:
                j = seen[key]
                raise DatasetError(f"{where}: frames {j} ({files[j]}) and {i} ({files[i]}) both use the {what} "
                                   f"{value}; {expected}")
            seen[key] = i
    flat = np.round(c2w[:, :3, :].reshape(len(c2w), -1), 9)
    _, first, counts = np.unique(flat, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        same = np.flatnonzero((flat == flat[first[np.argmax(counts > 1)]]).all(1))
        raise DatasetError(f"{where}: frames {', '.join(map(str, same))} ({', '.join(files[i] for i in same[:3])}) "
                           "have the same transform_matrix; expected one pose per photo")


def _downscaled_folder(root: Path, rel: str, factor: int) -> Path:
    """images/x.png -> images_<factor>/x.png (nerfstudio's convention for pre-downscaled copies)."""
    parts = Path(rel).parts
    if factor == 1 or len(parts) < 2:
        return root / rel
    return root / Path(f"{parts[0]}_{factor}", *parts[1:])


def dataset_frames(capture: Capture) -> tuple[Path, dict[str, Any], dict[str, dict]]:
    """The capture's dataset folder, its transforms.json ({} where it has none) and that file's frames by image
    name (`Capture.names`): where per-view extras such as depth and instance maps are named."""
    root = Path(capture.source.path)
    meta = load_json(root / TRANSFORMS) if (root / TRANSFORMS).is_file() else {}
    return root, meta, {frame_name(f["file_path"]): f for f in meta.get("frames", []) if "file_path" in f}


def read_instance_maps(capture: Capture) -> np.ndarray | None:
    """(N, H, W) int32 fruit instance ids of the capture's views at its image size (0: no fruit; ids need not
    agree across views), from the 16-bit PNGs its dataset's transforms.json names as each frame's
    `instance_path`; None where the dataset has none for some view."""
    root, _, frames = dataset_frames(capture)
    if any("instance_path" not in frames.get(name, {}) for name in capture.names):
        return None
    geometries = capture.source.image_geometry
    out = np.empty((len(capture), capture.height, capture.width), np.int32)
    for k, name in enumerate(capture.names):
        ids = _imread(dataset_file(root, frames[name]["instance_path"], f"{root / TRANSFORMS} ({name})",
                                   "instance_path"), cv2.IMREAD_UNCHANGED)
        if ids.ndim != 2:
            raise DatasetError(f"{root / frames[name]['instance_path']}: expected a one-channel instance map, "
                               f"got shape {ids.shape}")
        geometry = geometries.get(name)
        if (geometry is not None and list(ids.shape[::-1]) == list(geometry["size"])
                and any(v != 0.0 for v in geometry["dist"].values())):  # made on the photo as taken: its lens too
            ids, _ = undistort(ids, np.asarray(geometry["K"]), geometry["dist"], geometry["model"], cv2.INTER_NEAREST)
        out[k] = cv2.resize(ids, (capture.width, capture.height), interpolation=cv2.INTER_NEAREST)
    return out


def frame_name(file_path: str) -> str:
    """A frame's `file_path` -> the image's name in `Capture.names` (relative to its image folder; `..` resolved,
    so that no name leads out of a folder that masks are written into)."""
    parts = Path(os.path.normpath(file_path)).parts
    return str(Path(*parts[1:])) if len(parts) > 1 else file_path


def _default_semantic_path(file_path: str) -> str:
    parts = Path(file_path).parts
    return str(Path("semantics", *parts[1:]).with_suffix(".png")) if len(parts) > 1 else ""


def dataset_file(root: Path, rel, where: str, key: str) -> Path:
    """A path that a dataset file names (relative to the dataset folder) -> that file. An absolute path, or one
    that leads out of the folder through `..` or a symlink, is a DatasetError: outputs (masks, caches) are named
    after these paths, so one outside the folder could be written over."""
    text = str(rel)
    path = root / text
    if Path(text).is_absolute() or not path.resolve().is_relative_to(root.resolve()):
        raise DatasetError(f"{where}: '{key}' is {text!r}, which leads out of the dataset folder {root}; expected a "
                           "path inside it")
    return path


@dataclass
class _View:
    """One frame of transforms.json, read: its image and mask at the working size, and its camera."""

    image: np.ndarray | None  # (H, W, 3) uint8, until it is copied into the capture's images
    mask: np.ndarray | None  # (H, W) float32 fruit share; None where masks are not read, or the file is missing
    K: np.ndarray  # (3, 3) pinhole intrinsics of `image` (pixels)
    c2w: np.ndarray  # (4, 4) camera-to-world, OpenCV axes
    name: str  # the image's name in Capture.names
    geometry: dict  # how the file became `image` (size, K, distortion, model), for masks from elsewhere
    image_path: Path
    note: str | None = None  # a resized mask's warning
    missing_mask: str | None = None  # the mask file this frame names but the folder lacks


def _read_view(root: Path, frame: dict, idx: int, tf_path: Path, meta: dict, opts: LoadOptions, use_masks: bool,
               long_side: int | None) -> _View:
    """Frame `idx` of transforms.json -> its image (undistorted, at the working size), mask and camera; every
    problem a DatasetError naming the file and frame."""
    where = f"{tf_path} frame {idx}"
    if "file_path" not in frame:
        raise DatasetError(f"{where}: missing 'file_path'")
    if "transform_matrix" not in frame:
        raise DatasetError(f"{where} ({frame['file_path']}): missing 'transform_matrix'")
    where = f"{tf_path} frame {idx} ({frame['file_path']})"
    rel = str(frame["file_path"])
    dataset_file(root, rel, where, "file_path")
    try:
        matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: 'transform_matrix' is {frame['transform_matrix']!r}; expected a 4x4 list "
                           "of numbers") from None
    try:
        c2w_gl = check_rigid(matrix, f"{where} transform_matrix")
    except ValueError as e:
        raise DatasetError(str(e)) from None
    image_path = _downscaled_folder(root, rel, opts.downscale)
    loaded_downscaled = image_path.is_file() and opts.downscale > 1
    if not loaded_downscaled:
        image_path = root / rel
    image = read_image_u8(image_path)
    model, K, dist = _camera(frame, meta, where, image, image_path, loaded_downscaled)
    h, w = image.shape[:2]

    mask, note, missing = None, None, None
    if use_masks:
        sem_rel = frame.get("semantic_path") or _default_semantic_path(rel)
        dataset_file(root, sem_rel, where, "semantic_path")
        sem_path = _downscaled_folder(root, sem_rel, opts.downscale) if loaded_downscaled else root / sem_rel
        if not sem_path.is_file():
            missing = str(sem_path)
        else:
            mask, note = match_mask_size(read_mask(sem_path), (h, w), sem_path)

    geometry = {"size": [w, h], "K": K.tolist(), "dist": dist, "model": model}
    if model in DISTORTED_MODELS and any(v != 0.0 for v in dist.values()):
        if not opts.undistort:
            raise DatasetError(
                f"{where}: camera has lens distortion {dist} and data.undistort is false; "
                "set data.undistort=true to undistort with OpenCV"
            )
        image, new_k = undistort(image, K, dist, model, cv2.INTER_AREA)
        if mask is not None:
            mask, _ = undistort(mask, K, dist, model, cv2.INTER_LINEAR)
        K = new_k
    size = (w, h)
    if long_side is not None:
        size = fitted_size(w, h, long_side)
    elif opts.downscale > 1 and not loaded_downscaled:
        size = (round(w / opts.downscale), round(h / opts.downscale))
    if size != (w, h):
        K = np.diag([size[0] / w, size[1] / h, 1.0]) @ K
        image = resize_area(image, size)
        if mask is not None:
            mask = resize_area(mask, size)
    return _View(image, mask, K, opengl_to_opencv_c2w(c2w_gl), frame_name(rel), geometry, image_path, note, missing)


def _read_views(root: Path, frames: list, tf_path: Path, meta: dict, opts: LoadOptions, use_masks: bool,
                long_side: int | None) -> tuple[np.ndarray, np.ndarray | None, list[_View]]:
    """Every frame read into (N, H, W, 3) uint8 images and (N, H, W) float32 masks (None without masks), one view at
    a time so that only one photo is in memory at full size; the views keep their cameras, not their pixels."""
    images = masks = None
    views = []
    for idx, frame in enumerate(frames):
        view = _read_view(root, frame, idx, tf_path, meta, opts, use_masks, long_side)
        if images is None:
            images = np.empty((len(frames), *view.image.shape), dtype=np.uint8)
            masks = np.zeros((len(frames), *view.image.shape[:2]), dtype=np.float32) if use_masks else None
        elif view.image.shape != images.shape[1:]:
            raise DatasetError(f"{view.image_path}: images have different sizes: {view.image.shape[1]}x"
                               f"{view.image.shape[0]} (as loaded) against {images.shape[2]}x{images.shape[1]} for "
                               "the first; expected one size for all")
        images[idx] = view.image
        if view.mask is not None:
            masks[idx] = view.mask
        view.image = view.mask = None
        views.append(view)
    return images, masks, views


def _camera(frame: dict, meta: dict, where: str, image: np.ndarray, image_path: Path, loaded_downscaled: bool
            ) -> tuple[str, np.ndarray, dict[str, float]]:
    """A frame's camera model, pinhole K of `image` (the file as read, pixels) and distortion, checked."""
    model = str(frame.get("camera_model", meta.get("camera_model", "OPENCV"))).upper()
    if model not in PINHOLE_MODELS | DISTORTED_MODELS:
        raise DatasetError(
            f"{where}: unknown camera_model '{model}'; supported: {sorted(PINHOLE_MODELS | DISTORTED_MODELS)}"
        )
    w_full = _intrinsic(frame, meta, "w", where)
    h_full = _intrinsic(frame, meta, "h", where)
    fx = _intrinsic(frame, meta, "fl_x", where)
    fy = _intrinsic(frame, meta, "fl_y", where, fallback="fl_x")
    cx = _intrinsic(frame, meta, "cx", where)
    cy = _intrinsic(frame, meta, "cy", where)
    dist = {k: _number(frame.get(k, meta.get(k, 0.0)), where, k) for k in DISTORTION_KEYS}
    check_intrinsics(where, w_full, h_full, fx, fy, cx, cy, dist)
    h, w = image.shape[:2]
    sx, sy = w / w_full, h / h_full
    if not loaded_downscaled and (abs(sx - 1) > 1e-6 or abs(sy - 1) > 1e-6):
        raise DatasetError(f"{image_path}: image is {w}x{h} but transforms.json says {int(w_full)}x{int(h_full)}")
    if loaded_downscaled and abs(sx / sy - 1) > ASPECT_TOLERANCE:
        raise DatasetError(f"{image_path}: a {w}x{h} copy of a {int(w_full)}x{int(h_full)} image (another aspect "
                           f"ratio): a stale {image_path.parent.name}/ folder? delete it, or set data.downscale=1")
    return model, np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1.0]]), dist


def read_nerfstudio(folder: str | Path, options: LoadOptions | None = None, meta: dict | None = None,
                    points: np.ndarray | None = None, mask_dir: Path | None = None,
                    names: Sequence[str] | None = None) -> Capture:
    """Load a dataset folder in the FruitNeRF/nerfstudio layout (only the views `names` lists, when given).

    `meta` stands in for transforms.json and `points` for its sparse point cloud (the COLMAP reader
    builds both in memory); paths in `meta` are relative to `folder`. `mask_dir`: masks kept elsewhere
    (segment=files segment.path=...), which data.resolution=auto measures when the dataset has none.
    Each photo is resized to the working resolution as it is read, so only one sits in memory at full size.
    """
    opts = options or LoadOptions()
    root, tf_path, meta = _open_transforms(Path(folder), meta)
    frames = meta["frames"] if names is None else _named_frames(meta["frames"], names, tf_path)

    use_masks = opts.masks
    has_semantic_key = any("semantic_path" in f for f in frames)
    if use_masks and not has_semantic_key and not (root / "semantics").is_dir():
        use_masks = False

    long_side = _working_long_side(root, frames, meta, opts, use_masks, mask_dir, tf_path)
    images, masks, views = _read_views(root, frames, tf_path, meta, opts, use_masks, long_side)
    notes = [v.note for v in views if v.note]
    missing_masks = [v.missing_mask for v in views if v.missing_mask]
    names = [v.name for v in views]
    c2ws = [v.c2w for v in views]
    intr = [(v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]) for v in views]
    geometries = {v.name: v.geometry for v in views}  # how each file became the capture's image

    if missing_masks:
        shown = ", ".join(missing_masks[:5]) + (f" and {len(missing_masks) - 5} more" if len(missing_masks) > 5 else "")
        raise DatasetError(f"{root}: {len(missing_masks)} of {len(frames)} frames have no mask file: {shown}")
    for note in notes[:3]:
        warnings.warn(note, stacklevel=2)
    if len(notes) > 3:
        warnings.warn(f"... {len(notes) - 3} more masks were resized", stacklevel=2)

    check_distinct_views(tf_path, [str(f["file_path"]) for f in frames], np.stack(c2ws), names,
                         [str(f.get("semantic_path") or _default_semantic_path(str(f["file_path"]))) for f in frames])
    intr_arr = np.asarray(intr)
    cams = Cameras(np.stack(c2ws), *intr_arr.T, width=images.shape[2], height=images.shape[1])
    capture = Capture(
        images=images,
        cameras=cams,
        names=names,
        roi=ROI((0, 0, 0), (1, 1, 1)),  # placeholder, set below once points and scene files are read
        masks=masks,
        points=points if points is not None else _read_points(root, meta),
        source=Source(path=str(root), format="nerfstudio", applied_transform=meta.get("applied_transform"),
                      applied_scale=meta.get("applied_scale"), image_geometry=geometries),
    )
    if "sfm" not in meta:  # SfM's poses are in a frame of their own: the generator's files describe another one
        _attach_scene_files(capture, root)
    if opts.roi is not None:
        try:
            capture.roi = ROI.from_list(list(opts.roi))
        except ValueError as e:
            raise DatasetError(f"data.roi: {e}") from None
        capture.source.roi = "data.roi"
    if capture.source.roi is not None:
        warn_if_roi_misses_the_look_at(capture)
    return place_capture(capture, opts.frame)


def _named_frames(frames: list, names: Sequence[str], where: Path) -> list:
    """The frames of the views `names` lists, in the dataset's order; a name the dataset lacks is an error."""
    wanted = set(names)
    chosen = [f for f in frames if "file_path" in f and frame_name(str(f["file_path"])) in wanted]
    missing = wanted - {frame_name(str(f["file_path"])) for f in chosen}
    if missing:
        raise DatasetError(f"{where}: no frame for the views {sorted(missing)[:3]} (of {len(missing)} asked for); "
                           "was the row's layout made from another dataset?")
    return chosen


def _open_transforms(root: Path, meta: dict | None) -> tuple[Path, Path, dict]:
    """(dataset folder, the transforms file's path as errors name it, its content with a non-empty 'frames')
    for a folder, a .json file in one, or `meta` given in memory (a COLMAP model's)."""
    if root.is_file() and root.name.endswith(".json"):
        root, tf_path = root.parent, root
    else:
        tf_path = root / TRANSFORMS
    if meta is None:
        meta = load_json(tf_path)
    else:
        tf_path = root / "(COLMAP model)"
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{tf_path}: 'frames' must be a non-empty list")
    return root, tf_path, meta


def warn_if_roi_misses_the_look_at(capture: Capture) -> None:
    """A given ROI that leaves out the point the cameras' axes converge on is most likely in another frame or
    units than the cameras (a ROI from another SfM run): a warning with the numbers, since a capture along a row
    of trees may rightly look past its ROI."""
    look = nearest_point_to_axes(capture.cameras)
    if np.all(np.isfinite(look)) and not capture.roi.contains(look[None])[0]:
        lo, hi = np.round(capture.roi.lo, 3).tolist(), np.round(capture.roi.hi, 3).tolist()
        warnings.warn(f"the ROI ({capture.source.roi}: {lo} .. {hi}) does not contain the point the cameras look "
                      f"at, {np.round(look, 3).tolist()}; is it in the cameras' frame and units?", stacklevel=2)


def _working_long_side(root: Path, frames: list, meta: dict, opts: LoadOptions, use_masks: bool,
                       mask_dir: Path | None, where: Path) -> int | None:
    """data.resolution -> the long side each image is resized to as it is read (None: keep the size)."""
    setting = parse_resolution(opts.resolution)
    first = f"{where} frame 0"
    full_long_side = int(max(_intrinsic(frames[0], meta, "w", first), _intrinsic(frames[0], meta, "h", first)))
    cap = opts.resolution_auto.max_long_side
    if setting is None and opts.downscale == 1 and full_long_side > cap:
        # full-size photos would plan a fit of 10^5 steps or exhaust memory: the photos' own rule applies
        warnings.warn(f"{where}: the images are {full_long_side} px on the long side, above "
                      f"data.resolution_auto.max_long_side={cap}; working at data.resolution=auto (set "
                      "data.resolution to a long side in pixels to choose another)", stacklevel=3)
        setting = AUTO
    if setting is None or (setting == AUTO and opts.downscale > 1):  # an explicit downscale beats auto
        return None
    if opts.downscale > 1:
        raise DatasetError(f"data.resolution={opts.resolution} and data.downscale={opts.downscale} are both set; "
                           "set one of them")
    if use_masks:
        mask_files = [root / (f.get("semantic_path") or _default_semantic_path(str(f["file_path"]))) for f in frames]
        mask_files = [p for p in mask_files if p.is_file()]
    elif mask_dir is not None and Path(mask_dir).is_dir():
        mask_files = sorted(p for p in Path(mask_dir).iterdir() if p.suffix.lower() in MASK_SUFFIXES)
    else:
        mask_files = []
    return working_long_side(setting, full_long_side, mask_files, opts.resolution_auto)


def place_capture(capture: Capture, frame: FrameOptions) -> Capture:
    """The capture in its working frame with its ROI: the canonical frame (z up, the tree at the origin) unless the
    dataset gives an ROI (data.roi or scene.json: axis-aligned in the input frame) or data.frame.mode=input."""
    given = capture.source.roi is not None
    try:
        mode = FrameMode(frame.mode)
    except ValueError:
        raise DatasetError(f"data.frame.mode={frame.mode!r}; expected auto, canonical or input") from None
    if mode is FrameMode.input or (mode is FrameMode.auto and given):
        if not given:
            capture.roi = estimate_roi(capture.cameras, capture.points)
        return capture
    try:
        orientation, roi = place(capture.cameras, capture.points, frame)
    except ValueError as e:
        raise DatasetError(f"{capture.source.path or 'dataset'}: data.frame: {e}") from None
    if given:  # a given ROI still bounds the tree; its box in the canonical frame holds it
        roi = capture.roi.transformed(orientation.to_canonical)
    placed = capture.transformed(orientation.to_canonical)
    placed.roi = roi
    floor = roi_floor(placed.cameras, orientation.ground_height, frame)  # how far down the ROI may grow to fruit
    placed.source = replace(capture.source, frame={**orientation.summary(), "roi_floor": floor})
    return placed


def _read_points(root: Path, meta: dict) -> np.ndarray | None:
    """Sparse points from nerfstudio's `ply_file_path`, if the dataset has them."""
    rel = meta.get("ply_file_path")
    if not rel:
        return None
    path = dataset_file(root, rel, str(root / TRANSFORMS), "ply_file_path")
    if not path.is_file():
        warnings.warn(f"{path}: ply_file_path given in transforms.json but the file is missing; ignoring it", stacklevel=3)
        return None
    o3d = _open3d()

    points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    return points if len(points) else None


def _attach_scene_files(capture: Capture, root: Path) -> None:
    """Ground truth, fruit spec and ROI of synthetic scenes (scene.json, fruits.json), when present: in the frame of
    the dataset's poses, so never read for poses SfM found (`fruitsplat-evaluate` aligns those to the truth)."""
    scene_path, fruits_path = root / SCENE, root / FRUITS
    if scene_path.is_file():
        scene = load_json(scene_path)
        if "roi" in scene:
            try:
                capture.roi = ROI.from_list(scene["roi"])
            except ValueError as e:
                raise DatasetError(f"{scene_path}: key 'roi': {e}") from None
            capture.source.roi = "scene.json"
        if "fruit" in scene:
            f = scene["fruit"]
            capture.fruit = FruitSpec(f.get("name", "fruit"), f.get("shape", "sphere"), f.get("radius"),
                                      tuple(f.get("axes", (1.0, 1.0, 1.0))))
        capture.source.scene = scene
    if fruits_path.is_file():
        capture.truth = read_fruits(fruits_path)


def read_fruits(path: Path) -> Truth:
    """fruits.json ({"fruits": [{id, centre, radii, on_tree, in_roi, n_views}, ...]}) -> Truth."""
    records = load_json(path).get("fruits")
    if not isinstance(records, list):
        raise DatasetError(f"{path}: expected an object with a list under 'fruits'")
    try:
        return Truth(
            ids=np.array([r["id"] for r in records], dtype=np.int64),
            centres=np.array([r["centre"] for r in records], dtype=np.float64).reshape(-1, 3),
            radii=np.array([r["radii"] for r in records], dtype=np.float64).reshape(-1, 3),
            on_tree=np.array([r["on_tree"] for r in records], dtype=bool),
            in_roi=np.array([r["in_roi"] for r in records], dtype=bool),
            n_views=np.array([r.get("n_views", 0) for r in records], dtype=np.int64),
        )
    except KeyError as e:
        raise DatasetError(f"{path}: a fruit record lacks key {e}") from None


def source_frame(capture: Capture) -> Similarity:
    """Similarity from the capture's input world frame back to the frame before nerfstudio's
    `applied_transform` / `applied_scale` (e.g. the original COLMAP world)."""
    applied = capture.source.applied_transform
    forward = Similarity() if applied is None else Similarity.from_matrix(np.vstack([np.asarray(applied), [0, 0, 0, 1]])[:4])
    scale = capture.source.applied_scale
    if scale is not None:
        forward = Similarity(float(scale)).compose(forward)
    return forward.inverse()


def write_nerfstudio(capture: Capture, folder: str | Path, downscales: Sequence[int] = (),
                     extra: dict[str, Any] | None = None, frame_extras: Sequence[dict] | None = None) -> Path:
    """Write a capture in the FruitNeRF layout (in its input world frame); returns transforms.json's path.

    PNG images and 8-bit masks (fruit fraction x 255), optional images_<d>/ and semantics_<d>/ copies, and fruits.json /
    scene.json when the capture has truth, a fruit spec or a stored ROI. `extra` adds top-level keys,
    `frame_extras` one dict of keys per frame (e.g. nerfstudio's depth_file_path).
    """
    root = Path(folder)
    cap = capture if capture.to_input.is_identity() else capture.transformed(capture.to_input)
    cams = cap.cameras
    stems = [str(Path(n).with_suffix("")) for n in cap.names]
    if len(set(stems)) != len(stems):
        raise DatasetError(f"{root}: image names must be unique without their suffix; got duplicates")

    for factor in (1, *downscales):
        small = cap.downscaled(factor)
        suffix = "" if factor == 1 else f"_{factor}"
        for i, stem in enumerate(stems):
            write_image(root / f"images{suffix}" / f"{stem}.png", small.image(i))
            if small.masks is not None:
                write_mask(root / f"semantics{suffix}" / f"{stem}.png", small.masks[i])

    shared = {k: getattr(cams, k) for k in ("fx", "fy", "cx", "cy")}
    is_shared = all(np.all(v == v[0]) for v in shared.values())
    meta: dict[str, Any] = {"camera_model": "PINHOLE", "w": cams.width, "h": cams.height}
    if is_shared:
        meta.update(fl_x=float(cams.fx[0]), fl_y=float(cams.fy[0]), cx=float(cams.cx[0]), cy=float(cams.cy[0]))
    for key in ("applied_transform", "applied_scale"):
        if getattr(cap.source, key) is not None:
            meta[key] = getattr(cap.source, key)
    frames = []
    for i, stem in enumerate(stems):
        frame: dict[str, Any] = {
            "file_path": f"images/{stem}.png",
            "transform_matrix": opencv_to_opengl_c2w(cams.c2w[i]).tolist(),
        }
        if cap.masks is not None:
            frame["semantic_path"] = f"semantics/{stem}.png"
        if frame_extras is not None:
            frame.update(frame_extras[i])
        if not is_shared:
            frame.update(fl_x=float(cams.fx[i]), fl_y=float(cams.fy[i]), cx=float(cams.cx[i]), cy=float(cams.cy[i]))
        frames.append(frame)
    meta["frames"] = frames
    meta.update(extra or {})

    if cap.truth is not None:
        t = cap.truth
        write_json(root / FRUITS, {"fruits": [
            {"id": int(t.ids[k]), "centre": t.centres[k].tolist(), "radii": t.radii[k].tolist(),
             "on_tree": bool(t.on_tree[k]), "in_roi": bool(t.in_roi[k]), "n_views": int(t.n_views[k])}
            for k in range(len(t.ids))
        ]})
    scene = dict(cap.source.scene or {})
    if cap.source.roi or scene:
        scene["roi"] = cap.roi.to_list()
    if cap.fruit is not None:
        f = cap.fruit
        scene["fruit"] = {"name": f.name, "shape": f.shape, "radius": f.radius, "axes": list(f.axes)}
    if scene:
        write_json(root / SCENE, scene)
    tf_path = root / TRANSFORMS
    write_json(tf_path, meta)
    return tf_path
