"""Typed configs of the segmenters (conf/segment/*.yaml) and the per-fruit colour range (conf/fruit/*.yaml)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import List, Optional

from fruitsplat.domains import (Domain, at_least, between, device_name, fraction, int_between, knob, learning_rate,
                                non_negative, random_seed)


@dataclass
class HsvRange:
    """Where a fruit's colour lies in HSV: hue intervals in degrees [0, 360) (lo > hi wraps through 0,
    as red does), saturation and value in [0, 1]."""

    hue: List[List[float]] = knob(factory=lambda: [[340.0, 20.0]],
                                  items=Domain(lambda v: isinstance(v, (list, tuple)), "a [lo, hi] pair",
                                               items=between(0, 360)("hue bounds in degrees [0, 360]")))
    saturation: List[float] = knob(factory=lambda: [0.4, 1.0], items=fraction("saturation bounds in [0, 1]"))
    value: List[float] = knob(factory=lambda: [0.15, 1.0], items=fraction("value bounds in [0, 1]"))


@dataclass
class SegmentConfig:
    """Base of every segmenter config; `name` picks the implementation."""

    name: str = "files"
    cache: bool = True  # keep computed masks next to the dataset (semantics_<name>_<hash>/) and reuse them


@dataclass
class GtSegmentConfig(SegmentConfig):
    """The synthetic scene's exact masks."""

    name: str = "gt"
    cache: bool = False


@dataclass
class FilesSegmentConfig(SegmentConfig):
    """Masks from files: the dataset's own semantics/ (path null) or any folder with one mask per image."""

    name: str = "files"
    cache: bool = False
    path: Optional[str] = None  # folder of <image stem>.png|jpg masks; relative paths are from the dataset root


@dataclass
class ColorSegmentConfig(SegmentConfig):
    """HSV thresholds from the fruit preset, then morphology. Kernel sizes are fractions of the image's
    shorter side, so a photo of any resolution is cleaned the same way."""

    name: str = "color"
    # Gaussian pre-blur sigma (sensor noise; kills fruit a few pixels wide)
    blur_fraction: float = knob(0.0, non_negative("a share of the fruit's radius >= 0"))
    # opening radius: removes isolated fruit-coloured pixels
    open_fraction: float = knob(0.0, non_negative("a share of the fruit's radius >= 0"))
    # closing radius: bridges highlights and shadows inside a fruit
    close_fraction: float = knob(0.0, non_negative("a share of the fruit's radius >= 0"))
    # connected components smaller than this share of the image are dropped
    min_area_fraction: float = knob(2.0e-5, fraction("a share of the image in [0, 1]"))
    fill_holes: bool = True  # a fruit is a disc in the image: fill enclosed holes (specular highlights)


class TrainSource(str, Enum):
    synthetic = "synthetic"  # views of other seeds of the same scene preset
    folder = "folder"  # `path`


@dataclass
class UnetTrainConfig:
    """Where the U-Net's image/mask pairs come from when no weights are given."""

    source: TrainSource = TrainSource.synthetic
    path: Optional[str] = None  # a FruitNeRF-layout folder with images/ and semantics/ (source=folder)
    # synthetic scene seeds (never the evaluated one)
    seeds: List[int] = knob(factory=lambda: [101], items=random_seed("scene seeds >= 0"))
    n_views: int = knob(24, at_least(1))
    steps: int = knob(400, at_least(1))
    batch: int = knob(8, at_least(1))
    crop: int = knob(96, at_least(16)("pixels >= 16"))  # random training crops, pixels
    lr: float = knob(2.0e-3, learning_rate)
    weight_decay: float = knob(1.0e-4, non_negative)
    # BCE weight of fruit pixels; 0: from the class balance of the training masks
    positive_weight: float = knob(0.0, non_negative("a weight >= 0 (0: from the fruit share)"))
    seed: int = knob(0, random_seed)


@dataclass
class UnetSegmentConfig(SegmentConfig):
    """A small U-Net for binary fruit masks, trained here (CPU: minutes) or loaded from `weights`."""

    name: str = "unet"
    weights: Optional[str] = None  # a saved U-Net (.pt); null: train one (cached by its config)
    base_channels: int = knob(16, at_least(1))
    depth: int = knob(3, int_between(1, 8))  # down-sampling steps
    tile: int = knob(256, at_least(16)("pixels >= 16"))  # prediction tiles (pixels) for large photos
    overlap: int = knob(32, at_least(0)("pixels >= 0"))  # tile overlap (pixels), blended
    # probability -> binary mask (the cached masks keep the probability)
    threshold: float = knob(0.5, fraction("a probability in [0, 1]"))
    binary: bool = False  # true: write binary masks; false: probabilities
    train: UnetTrainConfig = field(default_factory=UnetTrainConfig)


@dataclass
class GroundedSamSegmentConfig(SegmentConfig):
    """Grounding DINO boxes from a text prompt, then SAM masks (the `transformers` implementations)."""

    name: str = "grounded_sam"
    dino: str = ""  # a local Grounding DINO checkpoint folder (transformers format)
    sam: str = ""  # a local SAM checkpoint folder (transformers format)
    prompt: Optional[str] = None  # null: the fruit preset's prompt (a singular noun, e.g. "apple")
    box_threshold: float = knob(0.3, fraction("a score in [0, 1]"))
    text_threshold: float = knob(0.25, fraction("a score in [0, 1]"))
    drop_large: bool = True  # the paper's filter: drop masks covering more than max_area_fraction of the image
    max_area_fraction: float = knob(0.2, fraction("a share of the image in [0, 1]"))
    max_boxes: int = knob(300, at_least(1))  # most boxes per image passed to SAM
    device: str = knob("auto", device_name)


SEGMENTERS = {"gt": GtSegmentConfig, "files": FilesSegmentConfig, "color": ColorSegmentConfig,
              "unet": UnetSegmentConfig, "grounded_sam": GroundedSamSegmentConfig}
