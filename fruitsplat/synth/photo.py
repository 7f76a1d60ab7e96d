"""Rendered pinhole views -> photo-like JPEGs: exposure and white-balance jitter, motion blur, radial
distortion, EXIF focal length, orientation and a phone's noisy GPS position; the fruit masks distorted the same way.

A grower's photos reach SfM with none of the synthetic dataset's conveniences: no poses, a lens that
bends straight lines, shots that differ in exposure and colour, a little shake, and some stored in the
sensor's orientation with an EXIF tag that turns them upright. `render=photo` makes captures like that
(README, "Photos with nothing known"), keeping the truth where the loader does not look.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np

from fruitsplat.capture import Cameras
from fruitsplat.domains import at_least, between, fraction, int_between, knob, non_negative, random_seed
from fruitsplat.io.images import (EXIF_FOCAL_35MM, EXIF_FOCAL_MM, EXIF_GPS_IFD, EXIF_IFD, EXIF_ORIENTATION,
                                  FULL_FRAME_WIDTH_MM, METRES_PER_DEGREE)

# EXIF orientation -> how the stored pixels are turned before writing (the reader undoes it):
# 6 "rotate 90° clockwise to display" means the stored image is the upright one turned 90° anticlockwise.
STORE_ROTATION = {6: cv2.ROTATE_90_COUNTERCLOCKWISE, 8: cv2.ROTATE_90_CLOCKWISE, 3: cv2.ROTATE_180}
GPS_ORIGIN = (47.3769, 8.5417, 400.0)  # latitude, longitude (degrees), altitude (m) of the scene's origin


@dataclass
class PhotoParams:
    """Mirrors `render.photo` (conf/render/photo.yaml): how renders are turned into photos."""

    enabled: bool = False
    width: int = knob(2048, at_least(16)("pixels >= 16"))  # photo size; replaces cameras.resolution / cameras.aspect
    height: int = knob(1536, at_least(16)("pixels >= 16"))
    jpeg_quality: int = knob(92, int_between(1, 100))
    exposure_jitter: float = knob(0.2, fraction)  # std of the per-shot exposure, in stops
    white_balance_jitter: float = knob(0.05, fraction)  # std of the per-shot red and blue gains relative to green
    # shake: a line kernel of up to this length (at 2048 px wide), random direction
    motion_blur_px: float = knob(2.0, non_negative("pixels >= 0"))
    # radial distortion of the lens (OpenCV k1, normalised coordinates)
    k1: float = knob(-0.04, between(-0.5, 0.5)("a radial distortion in [-0.5, 0.5]"))
    rotated_fraction: float = knob(0.2, fraction)  # shots stored in sensor orientation with EXIF orientation 6 or 8
    # EXIF GPS of each shot (x east, y north), off by this std in metres, as a phone's (0: none)
    gps_noise_m: float = knob(3.0, non_negative("metres >= 0 (0: no GPS)"))
    seed: int = knob(0, random_seed)


def distortion_maps(cams: Cameras, k1: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 maps: for each pixel of the distorted photo, where it falls in the pinhole render."""
    v, u = np.mgrid[0 : cams.height, 0 : cams.width].astype(np.float64)
    k = cams.K(0)
    pts = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], -1)[:, None, :]
    # undistortPoints inverts x_d = x (1 + k1 r²) for each distorted pixel: its ideal pinhole position
    ideal = cv2.undistortPoints(pts, k, np.array([k1, 0.0, 0.0, 0.0]), P=k)[:, 0, :] - 0.5
    return ideal[:, 0].reshape(u.shape).astype(np.float32), ideal[:, 1].reshape(u.shape).astype(np.float32)


def motion_kernel(length: float, angle: float) -> np.ndarray:
    """Normalised line kernel of `length` pixels at `angle` radians (a 1-pixel identity below 1 px)."""
    size = max(1, int(np.ceil(length)) | 1)
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    for t in np.linspace(-length / 2, length / 2, max(2, 4 * size)):
        x, y = int(round(c + t * np.cos(angle))), int(round(c + t * np.sin(angle)))
        kernel[y, x] += 1.0
    return kernel / kernel.sum()


def _dms(degrees: float) -> tuple[float, float, float]:
    d = abs(degrees)
    minutes = (d - int(d)) * 60
    return float(int(d)), float(int(minutes)), round((minutes - int(minutes)) * 60, 4)


def gps_tags(position: np.ndarray) -> dict[int, object]:
    """A world position (metres: x east, y north, z up) -> EXIF GPS tags around GPS_ORIGIN."""
    lat0, lon0, alt0 = GPS_ORIGIN
    lat = lat0 + position[1] / METRES_PER_DEGREE
    lon = lon0 + position[0] / (METRES_PER_DEGREE * np.cos(np.radians(lat0)))
    alt = alt0 + position[2]
    return {1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon),
            5: 0, 6: round(float(alt), 2)}


def photo_jpeg(rgb: np.ndarray, orientation: int, focal_mm: float, focal_35mm: float, quality: int,
               gps: dict[int, object] | None = None) -> bytes:
    """(H, W, 3) upright uint8 RGB -> JPEG bytes with EXIF orientation, focal lengths and GPS; the stored pixels are
    turned so that a reader applying the orientation gets the upright image back."""
    from PIL import Image

    stored = cv2.rotate(rgb, STORE_ROTATION[orientation]) if orientation in STORE_ROTATION else rgb
    image = Image.fromarray(stored)
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = orientation
    sub = exif.get_ifd(EXIF_IFD)
    sub[EXIF_FOCAL_MM] = float(focal_mm)
    sub[EXIF_FOCAL_35MM] = int(round(focal_35mm))
    if gps:
        exif.get_ifd(EXIF_GPS_IFD).update(gps)
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=quality, exif=exif.tobytes())
    return buf.getvalue()


class Photographer:
    """Turns view i's render into photo i; every shot's jitter is drawn from one seeded generator."""

    def __init__(self, p: PhotoParams, cams: Cameras, focal_mm: float):
        self.p, self.cams, self.focal_mm = p, cams, focal_mm
        self.rng = np.random.default_rng(p.seed)
        self.gps_rng = np.random.default_rng([p.seed, EXIF_GPS_IFD])  # its own stream: GPS moves no other draw
        self.map_x, self.map_y = distortion_maps(cams, p.k1)

    def shoot(self, i: int, rgb: np.ndarray, mask: np.ndarray) -> tuple[bytes, np.ndarray, int]:
        """Linear render (H, W, 3) in [0, 1] and mask (H, W) -> (JPEG bytes, distorted mask (H, W), orientation)."""
        p, rng = self.p, self.rng
        gains = 2.0 ** rng.normal(0, p.exposure_jitter) * np.array(
            [np.exp(rng.normal(0, p.white_balance_jitter)), 1.0, np.exp(rng.normal(0, p.white_balance_jitter))])
        image = np.clip(rgb * gains.astype(np.float32), 0, 1)
        length = rng.uniform(0, p.motion_blur_px) * self.cams.width / 2048
        image = cv2.filter2D(image, -1, motion_kernel(length, rng.uniform(0, np.pi)), borderType=cv2.BORDER_REFLECT)
        image = cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        mask = cv2.remap(mask, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        orientation = int(rng.choice([6, 8])) if rng.random() < p.rotated_fraction else 1
        focal_35 = float(self.cams.fx[i]) / self.cams.width * FULL_FRAME_WIDTH_MM
        gps = None
        if p.gps_noise_m > 0:
            gps = gps_tags(self.cams.centres[i] + self.gps_rng.normal(0, p.gps_noise_m, 3) * [1, 1, 2])  # height is worse
        data = photo_jpeg(np.rint(image * 255).astype(np.uint8), orientation, self.focal_mm, focal_35, p.jpeg_quality,
                          gps)
        return data, mask, orientation
