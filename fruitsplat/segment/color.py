"""Images (N, H, W, 3) in [0, 1] -> fruit masks (N, H, W) in {0, 1} from the fruit preset's HSV range.

No training: a pre-blur against leaf speckle, an HSV box test (hue intervals may wrap through red),
an opening that drops isolated pixels, a closing and hole filling that keep a fruit whole across its
highlight and shadow, and removal of components too small to be fruit. Kernel sizes scale with the
image, so a 4k photo and a 256² render are cleaned alike.
"""

from __future__ import annotations

import cv2
import numpy as np

from fruitsplat.errors import ConfigError
from fruitsplat.segment.config import ColorSegmentConfig, HsvRange


def check_range(colour: HsvRange) -> None:
    for lo_hi in colour.hue:
        if len(lo_hi) != 2 or not all(0 <= h <= 360 for h in lo_hi):
            raise ConfigError(f"fruit.colour.hue: expected [lo, hi] pairs in degrees 0..360, got {colour.hue}")
    for key in ("saturation", "value"):
        v = getattr(colour, key)
        if len(v) != 2 or not 0 <= v[0] <= v[1] <= 1:
            raise ConfigError(f"fruit.colour.{key}: expected [lo, hi] with 0 <= lo <= hi <= 1, got {v}")


def in_range(hsv: np.ndarray, colour: HsvRange) -> np.ndarray:
    """hsv (H, W, 3) float32 from OpenCV (hue in degrees, s and v in [0, 1]) -> (H, W) bool."""
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    hue_ok = np.zeros(h.shape, dtype=bool)
    for lo, hi in colour.hue:
        hue_ok |= ((h >= lo) & (h <= hi)) if lo <= hi else ((h >= lo) | (h <= hi))
    return (hue_ok & (s >= colour.saturation[0]) & (s <= colour.saturation[1])
            & (v >= colour.value[0]) & (v <= colour.value[1]))


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill regions of background that the border cannot reach (uint8 0/1 in, out)."""
    h, w = mask.shape
    flood = np.pad(mask, 1).copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    return mask | (1 - flood[1:-1, 1:-1])


class ColorSegmenter:
    def __init__(self, cfg: ColorSegmentConfig, colour: HsvRange):
        check_range(colour)
        self.cfg, self.colour = cfg, colour

    def segment_one(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) float in [0, 1] -> (H, W) float32 in {0, 1}."""
        cfg = self.cfg
        side = min(image.shape[:2])
        img = image.astype(np.float32)
        sigma = cfg.blur_fraction * side
        if sigma >= 0.3:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        mask = in_range(cv2.cvtColor(img, cv2.COLOR_RGB2HSV), self.colour).astype(np.uint8)
        r_open, r_close = round(cfg.open_fraction * side), round(cfg.close_fraction * side)
        if r_open > 0:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disc(r_open))
        if r_close > 0:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disc(r_close))
        if cfg.fill_holes:
            mask = _fill_holes(mask)
        min_area = cfg.min_area_fraction * image.shape[0] * image.shape[1]
        if min_area >= 1:
            n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            small = np.nonzero(stats[:, cv2.CC_STAT_AREA] < min_area)[0]
            mask[np.isin(labels, small[small > 0])] = 0
        return mask.astype(np.float32)
