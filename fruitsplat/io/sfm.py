"""Unposed photos in `folder/images/` -> pycolmap SfM on CPU -> `sparse/0/`, `sparse_pc.ply` and `transforms.json`.

The result is written in the FruitNeRF/nerfstudio layout (transforms.json last), so the next run
reads it directly and skips SfM.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import warnings
from dataclasses import dataclass, fields, replace
from enum import Enum
from pathlib import Path
from typing import List, Optional

import cv2
import numpy as np
from tqdm import tqdm

from fruitsplat.domains import Domain, at_least, fraction, knob, list_of, open_fraction, positive, random_seed
from fruitsplat.errors import DatasetError, SfMError
from fruitsplat.io.colmap import SPARSE_PLY, sparse_points, transforms_from_reconstruction
from fruitsplat.io.images import (EXIF_FOCAL_35MM, EXIF_GPS_IFD, EXIF_IFD, FULL_FRAME_WIDTH_MM, METRES_PER_DEGREE, plain,
                                  write_json)
from fruitsplat.io.resolution import fitted_size
from fruitsplat.io.nerfstudio import TRANSFORMS

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
# in a try's folder of .sfm_work: written once features and matches are complete, with what they depend on
MATCHED = "matched.json"
PREVIOUS = "sfm_previous"  # where a model, cloud and transforms.json that SfM would replace are kept
# Extraction and matching run in batches: one progress step each, and a point where Ctrl-C stops. A batch must
# be large enough that COLMAP's per-call start (threads, descriptor loading) stays small beside its work.
EXTRACT_BATCH = 10  # images
MATCH_BATCH = 300  # image pairs
PROGRESS_MIN_IMAGES = 20  # fewer images take seconds: no progress bars
# the feature count SfM tries again with when too few photos register: on the seed-2 pear photos, where 4,096
# registered 13 of 100, it registered 100 at twice the SfM time (experiments/results/photos_sfm.md)
MANY_FEATURES = 8192


class Matcher(str, Enum):
    exhaustive = "exhaustive"  # every pair; fine up to a few hundred images
    sequential = "sequential"  # neighbours in file order (video frames, a walk around the tree)
    spatial = "spatial"  # nearest neighbours by the photos' EXIF GPS positions, in any order


@dataclass
class SfMOptions:
    """Mirrors `data.sfm` in conf/data/colmap.yaml."""

    matcher: Matcher = Matcher.exhaustive
    # neighbours matched per image with the sequential matcher
    sequential_overlap: int = knob(10, at_least(1)("an integer >= 1 (neighbours matched per image)"))
    # nearest photos by GPS matched per photo with the spatial matcher
    spatial_neighbours: int = knob(20, at_least(1)("an integer >= 1 (nearest photos matched per photo)"))
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP model to estimate when intrinsics are unknown
    single_camera: bool = True  # one camera for all photos (one device, fixed zoom)
    # known [fx, fy, cx, cy] in pixels: PINHOLE, kept fixed
    intrinsics: Optional[List[float]] = knob(None, list_of(4, positive("pixels > 0"),
                                                           "[fx, fy, cx, cy] in pixels, each > 0, or null"))
    # pixels; larger images are downscaled for feature extraction
    max_image_size: int = knob(1600, at_least(16)("pixels >= 16"))
    max_num_features: int = knob(4096, at_least(16))  # per image (experiments/results/photos_sfm.md)
    min_registered_fraction: float = knob(0.8, fraction)  # fail below this fraction of registered images
    # below it, SfM runs once more with this many features (null, or not above max_num_features: no second try);
    # each try keeps its features and matches, so a rerun maps again without extracting
    retry_max_num_features: Optional[int] = knob(MANY_FEATURES, at_least(16)("an integer >= 16, or null (no second "
                                                                             "try)"), optional=True)
    # COLMAP registers a new image when its pose has this many 2D-3D inliers at this share of its matches (COLMAP:
    # 30 and 0.25; foliage repeats itself, so true matches are a small share: experiments/results/sfm_lemon_photo0.md)
    abs_pose_min_num_inliers: int = knob(15, at_least(3))
    abs_pose_min_inlier_ratio: float = knob(0.1, open_fraction)
    seed: int = knob(0, random_seed)
    num_threads: int = knob(-1, Domain(lambda v: isinstance(v, int) and (v >= 1 or v == -1),
                                       "an integer >= 1, or -1 (all cores)"))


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


@dataclass
class SfMImages:
    """The upright, downscaled copies SfM matches on, and how to get back to the photos."""

    folder: Path
    full_sizes: dict[str, tuple[int, int]]  # name -> upright (width, height) of the photo
    focal_px: float | None  # EXIF focal length in pixels of the copies (35 mm equivalent), if every photo has one
    gps: dict[str, np.ndarray | None] | None = None  # name -> EXIF GPS position (metres east, north, up), if read


def exif_focal_35mm(path: Path) -> float | None:
    """The photo's 35 mm-equivalent focal length from EXIF, or None."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            value = im.getexif().get_ifd(EXIF_IFD).get(EXIF_FOCAL_35MM)
    except (UnidentifiedImageError, OSError, ValueError):
        return None
    return float(value) if value else None


def exif_gps(path: Path) -> np.ndarray | None:
    """The photo's EXIF GPS fix as (latitude, longitude, altitude) in degrees and metres, or None."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            gps = im.getexif().get_ifd(EXIF_GPS_IFD)
    except (OSError, UnidentifiedImageError):
        return None
    if 2 not in gps or 4 not in gps:
        return None

    def degrees(dms, ref) -> float:
        value = sum(float(v) / 60**k for k, v in enumerate(dms))
        return -value if ref in ("S", "W") else value

    return np.array([degrees(gps[2], gps.get(1, "N")), degrees(gps[4], gps.get(3, "E")), float(gps.get(6, 0.0))])


def local_metres(fixes: np.ndarray) -> np.ndarray:
    """(N, 3) latitude, longitude, altitude -> (N, 3) metres east, north, up from their mean (flat over a field)."""
    mean = fixes.mean(0)
    east = (fixes[:, 1] - mean[1]) * METRES_PER_DEGREE * np.cos(np.radians(mean[0]))
    north = (fixes[:, 0] - mean[0]) * METRES_PER_DEGREE
    return np.stack([east, north, fixes[:, 2] - mean[2]], 1)


def spatial_pairs(names: list[str], gps: dict, neighbours: int) -> list[tuple[str, str]]:
    """Each photo with its `neighbours` nearest by GPS (horizontal distance), each pair once."""
    from scipy.spatial import cKDTree

    missing = [n for n in names if gps.get(n) is None]
    if missing:
        raise SfMError(f"data.sfm.matcher=spatial: {len(missing)} of {len(names)} photos carry no EXIF GPS position "
                       f"(e.g. {missing[0]}); use data.sfm.matcher=sequential for a walk in file order")
    xy = local_metres(np.stack([gps[n] for n in names]))[:, :2]
    k = min(neighbours + 1, len(names))
    _, idx = cKDTree(xy).query(xy, k=k)
    pairs = {tuple(sorted((i, int(j)))) for i, row in enumerate(np.atleast_2d(idx)) for j in row if j != i}
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def prepare_images(image_dir: Path, names: list[str], out: Path, max_size: int) -> SfMImages:
    """Upright copies (EXIF orientation applied, as the loader reads them) with the long side at most `max_size`:
    extraction and matching cost grows with the pixels, and COLMAP alone would not turn the photos upright."""
    from fruitsplat.io.images import _imread, write_bytes_atomic

    out.mkdir(parents=True, exist_ok=True)
    sizes, focals, gps = {}, [], {}
    for name in tqdm(names, desc="SfM: upright copies", unit="image", disable=len(names) < PROGRESS_MIN_IMAGES):
        image = _imread(image_dir / name, cv2.IMREAD_COLOR)
        h, w = image.shape[:2]
        sizes[name] = (w, h)
        size = fitted_size(w, h, max_size)
        if size != (w, h):
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        write_bytes_atomic(out / name, cv2.imencode(".png", image)[1].tobytes())
        f35 = exif_focal_35mm(image_dir / name)
        focals.append(None if f35 is None else f35 / FULL_FRAME_WIDTH_MM * max(size))
        gps[name] = exif_gps(image_dir / name)
    focal = float(np.median(focals)) if focals and all(f is not None for f in focals) else None
    return SfMImages(out, sizes, focal, gps)


def _extract_and_match(database: Path, copies: SfMImages, names: list[str], opts: SfMOptions) -> None:
    """SIFT features of the upright copies and their matches, into the COLMAP database."""
    import pycolmap

    sizes = {copies.full_sizes[n] for n in names}
    reader = pycolmap.ImageReaderOptions()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.sift.max_num_features = opts.max_num_features
    extraction.num_threads = opts.num_threads
    if opts.intrinsics is not None:
        if len(opts.intrinsics) != 4:
            raise ValueError(f"data.sfm.intrinsics must be [fx, fy, cx, cy], got {list(opts.intrinsics)}")
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(str(float(x)) for x in opts.intrinsics)
    else:
        reader.camera_model = opts.camera_model
        if copies.focal_px is not None and opts.camera_model in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
            # the EXIF focal is a starting point that bundle adjustment refines, not a constraint
            w, h = fitted_size(*copies.full_sizes[names[0]], opts.max_image_size)
            extra = ",0" if opts.camera_model == "SIMPLE_RADIAL" else ""
            reader.camera_params = f"{copies.focal_px},{w / 2},{h / 2}{extra}"
            log.info("SfM: EXIF focal length %.1f px as the prior", copies.focal_px)
    # one camera needs one image size: photos of mixed sizes each get their own
    mode = pycolmap.CameraMode.SINGLE if opts.single_camera and len(sizes) == 1 else pycolmap.CameraMode.AUTO
    log.info("SfM: extracting SIFT features from %d images", len(names))
    _extract(database, copies.folder, names, mode, reader, extraction)
    matcher = Matcher(opts.matcher)
    log.info("SfM: %s matching", matcher.value)
    if matcher is Matcher.sequential:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.sequential_overlap
        pycolmap.match_sequential(database, pairing_options=pairing, device=pycolmap.Device.cpu)
    elif matcher is Matcher.spatial:
        _match_pairs(database, spatial_pairs(names, copies.gps or {}, opts.spatial_neighbours))
    else:
        _match_pairs(database, [(a, b) for i, a in enumerate(names) for b in names[i + 1:]])


def _batches(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _extract(database: Path, folder: Path, names: list[str], mode, reader, extraction) -> None:
    """SIFT features of `names` into the database, a batch per call so that progress shows and Ctrl-C stops
    between batches. With one camera, the later batches join the first batch's camera."""
    import pycolmap

    single = mode == pycolmap.CameraMode.SINGLE
    with tqdm(total=len(names), desc="SfM: features", unit="image", disable=len(names) < PROGRESS_MIN_IMAGES) as bar:
        # COLMAP's AUTO mode groups images into cameras within one call only, so it gets one call
        for batch in _batches(names, EXTRACT_BATCH) if single else [names]:
            pycolmap.extract_features(database, folder, image_names=batch, camera_mode=mode, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
            if single:
                reader.existing_camera_id = _only_camera_id(database)
            bar.update(len(batch))


def _only_camera_id(database: Path) -> int:
    import pycolmap

    with pycolmap.Database.open(database) as db:
        cameras = db.read_all_cameras()
    if len(cameras) != 1:
        raise SfMError(f"{database}: expected one camera after extraction with data.sfm.single_camera, "
                       f"found {len(cameras)}")
    return cameras[0].camera_id


def _match_pairs(database: Path, pairs: list[tuple[str, str]]) -> None:
    """These pairs of images matched and verified (every pair: what COLMAP's exhaustive matcher does), a batch of
    pairs per call so that progress shows and Ctrl-C stops between batches."""
    import pycolmap

    pair_file = database.parent / "pairs.txt"
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pair_file)
    with tqdm(total=len(pairs), desc="SfM: matching", unit="pair", disable=len(pairs) < PROGRESS_MIN_IMAGES) as bar:
        for batch in _batches(pairs, MATCH_BATCH):
            pair_file.write_text("".join(f"{a} {b}\n" for a, b in batch))
            pycolmap.match_image_pairs(database, pairing_options=pairing, device=pycolmap.Device.cpu)
            bar.update(len(batch))
    pair_file.unlink()


def matching_key(image_dir: Path, names: list[str], opts: SfMOptions) -> str:
    """What the features and matches depend on: the photos (name, size, mtime) and the settings that shape them."""
    photos = [(n, (image_dir / n).stat().st_size, (image_dir / n).stat().st_mtime_ns) for n in names]
    settings = {k: getattr(opts, k) for k in ("matcher", "sequential_overlap", "camera_model", "single_camera",
                                              "intrinsics", "max_image_size", "max_num_features")}
    if Matcher(opts.matcher) is Matcher.spatial:  # a key that only the spatial matcher reads leaves the others' alone
        settings["spatial_neighbours"] = opts.spatial_neighbours
    blob = json.dumps({"photos": photos, "settings": settings}, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def sfm_fingerprint(image_dir: Path, opts: SfMOptions) -> str:
    """What a reconstruction depends on: the photos (name, size, mtime) and every SfM setting but the retry's,
    which only decides whether a second try runs (and the spatial matcher's, where another matcher runs). Kept in transforms.json, so that changed photos or settings
    are noticed instead of read through an old model."""
    unread = {"retry_max_num_features"} | ({"spatial_neighbours"} if Matcher(opts.matcher) is not Matcher.spatial else set())
    settings = plain({f.name: getattr(opts, f.name) for f in fields(SfMOptions) if f.name not in unread})
    blob = json.dumps({"photos": matching_key(image_dir, list_images(image_dir), opts), "settings": settings},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def matched_before(work: Path, key: str) -> SfMImages | None:
    """The copies of a run whose features and matches are complete for this key, else None."""
    marker = work / MATCHED
    if not marker.is_file() or not (work / "database.db").is_file():
        return None
    try:
        meta = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return None
    if meta.get("key") != key:
        return None
    return SfMImages(work / "images", {k: tuple(v) for k, v in meta["full_sizes"].items()}, meta["focal_px"])


def mapping_options(opts: SfMOptions):
    """pycolmap's incremental mapping options for these settings."""
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = opts.seed
    mapping.num_threads = opts.num_threads
    mapping.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    mapping.mapper.abs_pose_min_inlier_ratio = opts.abs_pose_min_inlier_ratio
    if opts.intrinsics is not None:  # known intrinsics stay as given
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_principal_point = False
        mapping.ba_refine_extra_params = False
    return mapping


def registration_advice(opts: SfMOptions) -> str:
    """What to try when too few photos register, for the settings that were used."""
    tries = ["more overlap between photos"]
    if Matcher(opts.matcher) is not Matcher.exhaustive:
        tries.append("data.sfm.matcher=exhaustive")
    if max(opts.max_num_features, opts.retry_max_num_features or 0) < MANY_FEATURES:
        tries.append(f"data.sfm.max_num_features={MANY_FEATURES} (foliage repeats itself: more features keep more "
                     "true matches)")
    return "Try " + ", ".join(tries[:-1]) + (" or " if len(tries) > 1 else "") + tries[-1] + "."


def sfm_tries(opts: SfMOptions) -> list[SfMOptions]:
    """The settings SfM tries in turn until enough photos register: the given ones, then more features."""
    more = opts.retry_max_num_features
    return [opts] + ([replace(opts, max_num_features=more)] if more and more > opts.max_num_features else [])


def _reconstruct(image_dir: Path, names: list[str], opts: SfMOptions, work: Path) -> tuple[dict, SfMImages]:
    """Features and matches for these settings in `work` (reused where an earlier run completed them), then
    incremental mapping -> (pycolmap's models by index, the copies they were matched on)."""
    import pycolmap

    key = matching_key(image_dir, names, opts)
    copies = matched_before(work, key)
    if copies is None:
        shutil.rmtree(work, ignore_errors=True)  # a previous, interrupted or other run left a half-filled database
        work.mkdir(parents=True)
        copies = prepare_images(image_dir, names, work / "images", opts.max_image_size)
        _extract_and_match(work / "database.db", copies, names, opts)
        write_json(work / MATCHED, {"key": key, "full_sizes": copies.full_sizes, "focal_px": copies.focal_px})
    else:
        log.info("SfM: features and matches of an earlier run of these photos and settings reused")
    shutil.rmtree(work / "sparse", ignore_errors=True)
    log.info("SfM: incremental mapping (%d features per image)", opts.max_num_features)
    with tqdm(total=len(names), desc="SfM: registering", unit="image", disable=len(names) < PROGRESS_MIN_IMAGES) as bar:
        # the mapper may start over from another pair, so the bar counts registrations and can pass the total
        models = pycolmap.incremental_mapping(work / "database.db", copies.folder, work / "sparse",
                                              options=mapping_options(opts),
                                              initial_image_pair_callback=lambda: bar.update(2),
                                              next_image_callback=lambda: bar.update(1))
    return models, copies


def keep_earlier_outputs(root: Path, paths: list[Path]) -> Path | None:
    """Move the model, cloud and transforms.json an earlier SfM run (or the user) left in `root` into a new
    `root/sfm_previous/<n>/`, with a warning naming it: SfM never deletes or overwrites what it did not write.
    Each move is one rename, so a kill at any point leaves every file whole in one place or the other."""
    present = [p for p in paths if p.exists()]
    if not present:
        return None
    base = root / PREVIOUS
    base.mkdir(exist_ok=True)
    n = 1 + max((int(d.name) for d in base.iterdir() if d.name.isdigit()), default=0)
    keep = base / str(n)
    for path in present:
        target = keep / path.relative_to(root)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
    warnings.warn(f"SfM: kept the earlier {', '.join(str(p.relative_to(root)) for p in present)} in {keep}",
                  stacklevel=3)
    return keep


def run_sfm(folder: str | Path, opts: SfMOptions | None = None) -> SfMReport:
    """Reconstruct camera poses for `folder/images/` and write the dataset files next to them."""
    opts = opts or SfMOptions()
    root = Path(folder)
    image_dir = root / "images"
    names = list_images(image_dir)
    matcher = Matcher(opts.matcher)
    start = time.perf_counter()
    tries = sfm_tries(opts)
    # one work folder per try, so that a rerun after a failure finds every try's features and matches
    works = [root / ".sfm_work" / f"features_{t.max_num_features}" for t in tries]
    if (root / ".sfm_work").is_dir():
        for old in set((root / ".sfm_work").iterdir()) - set(works):  # other settings' tries, older layouts
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink()
    needed = opts.min_registered_fraction * len(names)
    registered = []
    for n, (used, work) in enumerate(zip(tries, works)):
        models, copies = _reconstruct(image_dir, names, used, work)
        registered.append(max((m.num_reg_images() for m in models.values()), default=0))
        if models and registered[-1] >= needed:
            break
        if n + 1 < len(tries):
            warnings.warn(f"SfM registered {registered[-1]} of {len(names)} images with data.sfm.max_num_features="
                          f"{used.max_num_features}; trying again with {tries[n + 1].max_num_features} "
                          "(data.sfm.retry_max_num_features)", stacklevel=2)
    else:
        counts = ", then ".join(f"{r} ({t.max_num_features} features)" for r, t in zip(registered, tries))
        raise SfMError(
            f"{root}: SfM registered {counts} of {len(names)} images in its largest model, below "
            f"data.sfm.min_registered_fraction={opts.min_registered_fraction} (needs {int(np.ceil(needed))}). "
            f"{registration_advice(tries[-1])}"
        )
    n_registered = registered[-1]
    seconds = time.perf_counter() - start
    rec = max(models.values(), key=lambda m: m.num_reg_images())
    full = {rec.image(i).camera_id: copies.full_sizes[rec.image(i).name] for i in rec.reg_image_ids()}
    for camera_id, size in full.items():  # intrinsics of the copies -> of the photos the loader reads
        camera = rec.camera(camera_id)
        camera.rescale(*size)
        if (camera.width, camera.height) != size:
            raise SfMError(f"{root}: could not rescale SfM camera {camera_id} to the photos' {size[0]}x{size[1]}")

    model_dir = root / "sparse" / "0"
    staging = work / "best"
    shutil.rmtree(staging, ignore_errors=True)  # a run killed while writing it
    staging.mkdir()
    rec.write(str(staging))
    keep_earlier_outputs(root, [model_dir, root / SPARSE_PLY, root / TRANSFORMS])
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, model_dir)

    from fruitsplat.cloud import save_points  # cloud imports io: here, not at the top

    points = sparse_points(rec)
    save_points(root / SPARSE_PLY, points, np.full((len(points), 3), 0.5, np.float32))
    meta = transforms_from_reconstruction(rec, model_dir)
    meta["colmap_model"] = str(model_dir.relative_to(root))
    meta["ply_file_path"] = SPARSE_PLY
    meta["sfm"] = {"n_images": len(names), "n_registered": n_registered, "seconds": round(seconds, 2),
                   "matcher": matcher.value, "max_num_features": used.max_num_features,
                   "fingerprint": sfm_fingerprint(image_dir, opts),
                   "tries": [{"max_num_features": t.max_num_features, "n_registered": r}
                             for t, r in zip(tries, registered)]}
    write_json(root / TRANSFORMS, meta)
    shutil.rmtree(root / ".sfm_work", ignore_errors=True)
    log.info("SfM: registered %d/%d images, %d points, %.1f s", n_registered, len(names), len(points), seconds)
    return SfMReport(len(names), n_registered, len(points), seconds, model_dir)
