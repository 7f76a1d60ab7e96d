"""Image and mask files -> float arrays (and back), lens undistortion, atomic writes, JSON-ready values.

Mask rules (FruitNeRF layout): PNG masks may be 0/1 or full-range (8-bit /255, 16-bit /65535); JPG masks are
binarised at half their range (> 125, or > 0.5 for 0/1 masks, whose compression noise stays within a few levels)
because compression smears their edges; RGB masks use the first channel, or the one colour they hold where that
channel is empty. A label map (a palette PNG, class indices such as {0, 1, 2}) with one class besides 0 reads that
class as fruit; one with several is refused. JPEG (and TIFF, WebP) images and masks
are turned upright by their EXIF orientation. Images with alpha are composited over white (the convention of
nerfstudio's RGBA datasets) rather than losing what alpha says.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fruitsplat.capture import resize_area
from fruitsplat.errors import DatasetError

JPEG_SUFFIXES = {".jpg", ".jpeg"}
MASK_SUFFIXES = (".png", ".jpg", ".jpeg")  # mask files a folder of masks may hold
JPEG_MASK_THRESHOLD = 125
# A 0/1 mask saved as JPEG reads back as 0..~3 (compression noise); a 0/255 one never peaks this low.
JPEG_BINARY_PEAK = 8
# A mask whose values are few small integers (at most this many classes, each at most this number) is a label map
# (a segmenter's class indices, VOC's 20 classes), not grey levels: no fruit mask is that dark at full range.
MAX_LABEL_CLASSES = 20
VOID_INDEX = 255  # a palette label map's "unlabelled" index (VOC's object borders): not fruit
ALPHA_BACKGROUND = 1.0  # white, what an image with alpha is composited over
EXIF_SUFFIXES = JPEG_SUFFIXES | {".tif", ".tiff", ".webp"}  # formats that carry an EXIF orientation
EXIF_ORIENTATION = 0x0112
EXIF_IFD = 0x8769  # the Exif sub-IFD holding the focal lengths
EXIF_FOCAL_MM = 0x920A
EXIF_FOCAL_35MM = 0xA405
EXIF_GPS_IFD = 0x8825  # the GPS sub-IFD: latitude (2), longitude (4), altitude (6) and their refs
METRES_PER_DEGREE = 111_320.0  # of latitude; of longitude times cos(latitude): flat over a field or an orchard
FULL_FRAME_WIDTH_MM = 36.0  # the 35 mm-equivalent focal length is defined on a 36 mm wide sensor


# EXIF orientation -> the turns that make the stored pixels upright (mirrored orientations: flip first)
UPRIGHT = {2: (True, None), 3: (False, cv2.ROTATE_180), 4: (True, cv2.ROTATE_180),
           5: (True, cv2.ROTATE_90_COUNTERCLOCKWISE), 6: (False, cv2.ROTATE_90_CLOCKWISE),
           7: (True, cv2.ROTATE_90_CLOCKWISE), 8: (False, cv2.ROTATE_90_COUNTERCLOCKWISE)}


def exif_orientation(path: Path) -> int:
    """The EXIF orientation tag of an image file (1, upright, when it has none); reads the header only."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return int(im.getexif().get(EXIF_ORIENTATION, 1))
    except (UnidentifiedImageError, OSError, ValueError):
        return 1


def upright(image: np.ndarray, orientation: int) -> np.ndarray:
    """Stored pixels (H, W, ...) -> the image as it is meant to be seen, given its EXIF orientation."""
    flip, turn = UPRIGHT.get(orientation, (False, None))
    if flip:
        image = cv2.flip(image, 1)
    return image if turn is None else cv2.rotate(image, turn)


def _imread(path: Path, flags: int) -> np.ndarray:
    """An image file's pixels, upright. cv2 turns IMREAD_COLOR/GRAYSCALE reads by EXIF but not IMREAD_UNCHANGED
    (needed for 16-bit and alpha), so cv2's own turn is always switched off and the orientation applied here once."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise DatasetError(f"{path}: not a readable image (corrupt or unsupported format)")
    return upright(image, exif_orientation(path)) if path.suffix.lower() in EXIF_SUFFIXES else image


def _read_rgb(path: Path) -> np.ndarray:
    """RGB image file -> its (H, W, 3) uint8 or uint16 pixels; grey images are expanded, alpha composited."""
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"{path}: {image.dtype} pixels; expected an 8- or 16-bit image")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        full = 65535.0 if image.dtype == np.uint16 else 255.0
        alpha = image[:, :, 3:].astype(np.float32) / full
        rgb = image[:, :, :3].astype(np.float32) * alpha + ALPHA_BACKGROUND * full * (1 - alpha)
        image = np.clip(np.rint(rgb), 0, full).astype(image.dtype)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_image(path: Path) -> np.ndarray:
    """RGB image file -> float32 (H, W, 3) in [0, 1]; grey images are expanded, alpha composited over white."""
    image = _read_rgb(path)
    return image.astype(np.float32) / (65535.0 if image.dtype == np.uint16 else 255.0)


def read_image_u8(path: Path) -> np.ndarray:
    """RGB image file -> uint8 (H, W, 3), the way a capture keeps its images; 16-bit pixels are rounded to 8."""
    image = _read_rgb(path)
    return ((image.astype(np.uint32) + 128) // 257).astype(np.uint8) if image.dtype == np.uint16 else image


def _palette_indices(path: Path) -> np.ndarray | None:
    """The class indices of a palette (indexed-colour) PNG, upright; None for any other file."""
    if path.suffix.lower() != ".png":
        return None
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im) if im.mode == "P" else None
    except OSError:
        return None


def _one_class(mask: np.ndarray, path: Path, palette: bool = False) -> np.ndarray | None:
    """A label map (a palette PNG's indices, small class numbers such as {0, 1, 2}, or an RGB mask in colours)
    -> fruit = 1 where it has exactly one class besides background 0; a DatasetError where it has several, since
    which of them is fruit cannot be told; None for a fruit mask (grey levels, 0/1 or a probability)."""
    if mask.ndim == 3:
        mask = mask[:, :, :3]
        if mask[:, :, 2].any():  # cv2's BGR: the file's first (red) channel holds the fruit
            return None
        colours = np.unique(mask.reshape(-1, 3), axis=0)
        if len(colours) > MAX_LABEL_CLASSES + 1:
            return None
        classes = [c for c in colours.tolist() if any(c)]
        if len(classes) == 1:
            return (mask == np.asarray(classes[0])).all(2).astype(np.float32)
        shown = ", ".join(str(tuple(c[::-1][:3])) for c in classes[:4])  # cv2's BGR -> RGB
        more = ", ..." if len(classes) > 4 else ""
        raise DatasetError(f"{path}: a colour label map with {len(classes)} classes ({shown}{more}); expected a fruit "
                           "mask (fruit in the first channel, or one colour on black)")
    if palette:
        mask = np.where(mask == VOID_INDEX, 0, mask)
    values = np.unique(mask)
    if not palette and (len(values) > MAX_LABEL_CLASSES + 1 or values.max() <= 1 or values.max() > MAX_LABEL_CLASSES):
        return None
    if values.max() == 0:
        return mask.astype(np.float32)
    classes = [int(v) for v in values if v != 0]
    if len(classes) == 1:
        return (mask == classes[0]).astype(np.float32)
    raise DatasetError(f"{path}: a label map of class indices {[int(v) for v in values]}; expected a fruit mask "
                       "(fruit 255 or 1 on 0): save the fruit class alone")


def read_mask(path: Path) -> np.ndarray:
    """Mask file -> float32 (H, W) in [0, 1] following the module's mask rules."""
    indices = _palette_indices(path)
    mask = _imread(path, cv2.IMREAD_UNCHANGED) if indices is None else indices
    labels = _one_class(mask, path, palette=indices is not None) if path.suffix.lower() not in JPEG_SUFFIXES else None
    if labels is not None:
        return labels
    if mask.ndim == 3:
        # cv2 loads BGR(A); "first channel" of an RGB mask is R.
        mask = mask[:, :, 2] if mask.shape[2] >= 3 else mask[:, :, 0]
    peak = float(mask.max()) if mask.size else 0.0
    if path.suffix.lower() in JPEG_SUFFIXES:
        return (mask > (0.5 if peak <= JPEG_BINARY_PEAK else JPEG_MASK_THRESHOLD)).astype(np.float32)
    if peak <= 1.0:
        return mask.astype(np.float32)
    scale = 65535.0 if mask.dtype == np.uint16 else 255.0  # by the file's bit depth, not by its values
    return np.clip(mask.astype(np.float32) / scale, 0.0, 1.0)


def match_mask_size(mask: np.ndarray, shape_hw: tuple[int, int], path: Path) -> tuple[np.ndarray, str | None]:
    """Bring a mask to its image's size.

    Policy: a mask with the image's aspect ratio but another resolution (masks saved at a different
    scale) is resized with nearest-neighbour and a warning message is returned; a mask with another
    aspect ratio cannot belong to the image and is refused.
    """
    h, w = shape_hw
    mh, mw = mask.shape
    if (mh, mw) == (h, w):
        return mask, None
    if abs(mw / mh - w / h) > 0.01 * (w / h):
        raise DatasetError(f"{path}: mask is {mw}x{mh} but its image is {w}x{h} (different aspect ratio)")
    resized = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
    return resized, f"{path}: mask is {mw}x{mh}, image is {w}x{h}; resized the mask (nearest-neighbour)"


def conform_mask(mask: np.ndarray, geometry: dict | None, shape_hw: tuple[int, int], path: Path
                 ) -> tuple[np.ndarray, str | None]:
    """A mask made on the photo file (its size, its lens) -> the capture's image: undistorted and area-resized the
    way the loader treated the photo (`geometry`: size [w, h], K, dist, model of the file as read). Masks of
    any other size go through `match_mask_size`."""
    if geometry is None or list(mask.shape[::-1]) != list(geometry["size"]):
        return match_mask_size(mask, shape_hw, path)
    if any(v != 0.0 for v in geometry["dist"].values()):
        mask, _ = undistort(mask, np.asarray(geometry["K"]), geometry["dist"], geometry["model"], cv2.INTER_LINEAR)
    return resize_area(mask, shape_hw[::-1]), None  # the fruit fraction, like the images


def to_uint8(image: np.ndarray) -> np.ndarray:
    """float in [0, 1] -> uint8 (0..255); uint8 passes through."""
    image = np.asarray(image)
    return image if image.dtype == np.uint8 else np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def umask() -> int:
    """The process's umask, read without changing it where /proc has it (os.umask can only swap)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def share_as_umask(path: str | Path, directory: bool = False) -> None:
    """Give a file made by mkstemp (0600) or a folder made by mkdtemp (0700) the mode any tool's output has, so
    colleagues can read a run folder and share a cache: 0666 / 0777 less the umask."""
    os.chmod(path, (0o777 if directory else 0o666) & ~umask())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """`data` into `path` through a temporary sibling and one rename: a crash never leaves half a file, and a
    symlink at `path` is replaced, never written through."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        share_as_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_image(path: Path, image: np.ndarray) -> None:
    """(H, W, 3) RGB, float in [0, 1] or uint8 -> 8-bit PNG/JPG, written atomically."""
    bgr = cv2.cvtColor(to_uint8(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix or ".png", bgr)
    if not ok:
        raise DatasetError(f"{path}: could not encode image")
    write_bytes_atomic(path, buf.tobytes())


def write_mask(path: Path, mask: np.ndarray) -> None:
    """float (H, W) in [0, 1] -> single-channel 8-bit PNG with fruit = 255, written atomically."""
    ok, buf = cv2.imencode(".png", to_uint8(mask))
    if not ok:
        raise DatasetError(f"{path}: could not encode mask")
    write_bytes_atomic(path, buf.tobytes())


def plain(obj: Any) -> Any:
    """Dataclasses / enums / numpy / paths -> JSON-ready values (for files and for cache keys)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return plain(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path, obj: Any) -> None:
    """JSON written atomically (temp file + rename), so a crash never leaves half a file."""
    write_bytes_atomic(path, (json.dumps(obj, indent=2) + "\n").encode())


def undistort(image: np.ndarray, K: np.ndarray, dist: dict[str, float], model: str,
              interpolation: int) -> tuple[np.ndarray, np.ndarray]:
    """Remove lens distortion; returns the undistorted image and its pinhole K (same image size).

    model: OPENCV (nerfstudio's: radial k1..k4, tangential p1, p2) or OPENCV_FISHEYE (k1..k4). The new K keeps every
    output pixel valid (alpha = 0) so no black borders leak into training.
    """
    h, w = image.shape[:2]
    if model == "OPENCV_FISHEYE":
        coeffs = np.array([dist.get(k, 0.0) for k in ("k1", "k2", "k3", "k4")])
        new_k = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, coeffs, (w, h), np.eye(3), balance=0.0)
        map1, map2 = cv2.fisheye.initUndistortRectifyMap(K, coeffs, np.eye(3), new_k, (w, h), cv2.CV_32FC1)
    else:
        # nerfstudio's OPENCV model is radial k1..k4 (r^2..r^8) plus tangential p1, p2; OpenCV's own k4 is a
        # denominator term of its rational model, so the map is evaluated here and only the new K is OpenCV's
        k1, k2, k3, k4, p1, p2 = (dist.get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
        new_k, _ = cv2.getOptimalNewCameraMatrix(K, np.array([k1, k2, p1, p2, k3]), (w, h), 0.0, (w, h))
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        x, y = (u - new_k[0, 2]) / new_k[0, 0], (v - new_k[1, 2]) / new_k[1, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        map1 = (K[0, 0] * xd + K[0, 2]).astype(np.float32)
        map2 = (K[1, 1] * yd + K[1, 2]).astype(np.float32)
    out = cv2.remap(image, map1, map2, interpolation, borderMode=cv2.BORDER_REPLICATE)
    return out, new_k
