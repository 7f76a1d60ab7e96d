"""Typed configs of the segmenters (conf/segment/*.yaml) and the per-fruit colour range (conf/fruit/*.yaml)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional


@dataclass
class HsvRange:
    """Where a fruit's colour lies in HSV: hue intervals in degrees [0, 360) (lo > hi wraps through 0,
    as red does), saturation and value in [0, 1]."""

    hue: List[List[float]] = field(default_factory=lambda: [[340.0, 20.0]])
    saturation: List[float] = field(default_factory=lambda: [0.4, 1.0])
    value: List[float] = field(default_factory=lambda: [0.15, 1.0])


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
    blur_fraction: float = 0.0  # Gaussian pre-blur sigma (sensor noise; kills fruit a few pixels wide)
    open_fraction: float = 0.0  # opening radius: removes isolated fruit-coloured pixels
    close_fraction: float = 0.0  # closing radius: bridges highlights and shadows inside a fruit
    min_area_fraction: float = 2.0e-5  # connected components smaller than this share of the image are dropped
    fill_holes: bool = True  # a fruit is a disc in the image: fill enclosed holes (specular highlights)


@dataclass
class UnetTrainConfig:
    """Where the U-Net's image/mask pairs come from when no weights are given."""

    source: str = "synthetic"  # synthetic: views of other seeds of the same scene preset | folder: `path`
    path: Optional[str] = None  # a FruitNeRF-layout folder with images/ and semantics/ (source=folder)
    seeds: List[int] = field(default_factory=lambda: [101])  # synthetic scene seeds (never the evaluated one)
    n_views: int = 24
    steps: int = 400
    batch: int = 8
    crop: int = 96  # random training crops, pixels
    lr: float = 2.0e-3
    weight_decay: float = 1.0e-4
    positive_weight: float = 0.0  # BCE weight of fruit pixels; 0: from the class balance of the training masks
    seed: int = 0


@dataclass
class UnetSegmentConfig(SegmentConfig):
    """A small U-Net for binary fruit masks, trained here (CPU: minutes) or loaded from `weights`."""

    name: str = "unet"
    weights: Optional[str] = None  # a saved U-Net (.pt); null: train one (cached by its config)
    base_channels: int = 16
    depth: int = 3  # down-sampling steps
    tile: int = 256  # prediction tiles (pixels) for large photos
    overlap: int = 32  # tile overlap (pixels), blended
    threshold: float = 0.5  # probability -> binary mask (the cached masks keep the probability)
    binary: bool = False  # true: write binary masks; false: probabilities
    train: UnetTrainConfig = field(default_factory=UnetTrainConfig)


@dataclass
class GroundedSamSegmentConfig(SegmentConfig):
    """Grounding DINO boxes from a text prompt, then SAM masks (the `transformers` implementations)."""

    name: str = "grounded_sam"
    dino: str = ""  # a local Grounding DINO checkpoint folder (transformers format)
    sam: str = ""  # a local SAM checkpoint folder (transformers format)
    prompt: Optional[str] = None  # null: the fruit preset's prompt (a singular noun, e.g. "apple")
    box_threshold: float = 0.3
    text_threshold: float = 0.25
    drop_large: bool = True  # the paper's filter: drop masks covering more than max_area_fraction of the image
    max_area_fraction: float = 0.2
    max_boxes: int = 300  # most boxes per image passed to SAM
    device: str = "auto"


SEGMENTERS = {"gt": GtSegmentConfig, "files": FilesSegmentConfig, "color": ColorSegmentConfig,
              "unet": UnetSegmentConfig, "grounded_sam": GroundedSamSegmentConfig}
