"""`data.resolution` and fruit mask files -> the long side, in pixels, of the images the run works on.

A fit's cost grows with the pixels, and what it can resolve is set by a fruit's size in pixels: 6000×4000
photos of a tree cost 90× the pixels of 640 px ones, and a fruit 30 px across gains nothing a fruit 12 px
across lacks. `auto` therefore reads a fruit's radius in pixels from the masks and picks the long side at
which a fruit spans `fruit_radius_px`; an explicit number is a long side in pixels; null keeps the images'
size (or `data.downscale`). Images are never enlarged.

The radius in pixels is the area-weighted median of the masks' blob semi-axes (`size.blob_semi_axes`): the
blob a random fruit pixel belongs to. An unweighted median would follow the many leaf-cut slivers, whose
number grows with the resolution; weighting by area follows the fruit, so the reading scales with the image.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from fruitsplat.domains import at_least, knob, positive
from fruitsplat.errors import DatasetError

log = logging.getLogger(__name__)
AUTO = "auto"
MEASURED_VIEWS = 8  # masks measured for the fruit size in pixels, evenly spread over the capture
MIN_BLOB_AREA_PX = 6  # smaller blobs, at the masks' own resolution, are speckle, not fruit


@dataclass
class ResolutionOptions:
    """Mirrors `data.resolution_auto` (conf/data/*.yaml): how `data.resolution=auto` picks the long side."""

    # a fruit's radius in working pixels (the default 256 px apple renders read 5.9)
    fruit_radius_px: float = knob(6.0, positive("pixels > 0"))
    min_long_side: int = knob(256, at_least(16)("pixels >= 16"))  # coarser camera geometry fails whatever the fruit
    max_long_side: int = knob(1600, at_least(16)("pixels >= 16"))  # bounds the fit's cost on trees of tiny fruit
    # the long side when there are no masks to measure (a segmenter makes them later)
    without_masks: int = knob(1024, at_least(16)("pixels >= 16"))


def parse_resolution(value) -> Optional[int | str]:
    """data.resolution as configured -> None, "auto" or a positive long side in pixels."""
    if value is None:
        return None
    text = str(value).strip().lower()
    if text in ("", "null", "none"):
        return None
    if text == AUTO:
        return AUTO
    try:
        long_side = int(text)
    except ValueError:
        long_side = 0
    if long_side <= 0:
        raise DatasetError(f"data.resolution={value!r}; expected auto, a long side in pixels (e.g. 1024) or null")
    return long_side


def fruit_radius_fraction(mask_files: Sequence[Path]) -> tuple[float | None, int]:
    """Mask files -> (a fruit's radius as a fraction of the masks' long side, blobs measured); (None, 0) without
    fruit blobs. A fraction, so masks stored at another size than their photos measure the same."""
    from fruitsplat.io.images import read_mask
    from fruitsplat.size import blob_semi_axes, weighted_median

    if not mask_files:
        return None, 0
    picked = np.unique(np.linspace(0, len(mask_files) - 1, min(MEASURED_VIEWS, len(mask_files))).round().astype(int))
    semi, area = [], []
    for i in picked:
        mask = read_mask(Path(mask_files[i]))
        axes, pixels = blob_semi_axes(mask, MIN_BLOB_AREA_PX, max_blobs=100_000)
        semi.extend(axes / max(mask.shape))
        area.extend(len(p) for p in pixels)
    if not semi:
        return None, 0
    return weighted_median(np.asarray(semi), np.asarray(area, dtype=np.float64)), len(semi)


def working_long_side(setting: int | str, full_long_side: int, mask_files: Sequence[Path],
                      opts: ResolutionOptions) -> int:
    """The long side to resize images of `full_long_side` pixels to; `setting` as `parse_resolution` returns it."""
    if setting != AUTO:
        return min(int(setting), full_long_side)
    fraction, blobs = fruit_radius_fraction(mask_files)
    if fraction is None:
        long_side = min(opts.without_masks, full_long_side)
        log.info("data.resolution=auto: no fruit masks to measure; long side %d px (data.resolution_auto.without_masks)",
                 long_side)
        return long_side
    wanted = opts.fruit_radius_px / fraction
    long_side = int(round(min(max(wanted, opts.min_long_side), opts.max_long_side, full_long_side)))
    log.info("data.resolution=auto: a fruit's radius is %.1f px at %d px (%d blobs); long side %d px",
             fraction * full_long_side, full_long_side, blobs, long_side)
    return long_side


def fitted_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """(width, height) scaled so the long side is at most `long_side` pixels (aspect kept, at least 1 px); an
    image already that small keeps its size."""
    factor = long_side / max(width, height)
    if factor >= 1.0:
        return width, height
    return max(1, round(width * factor)), max(1, round(height * factor))
