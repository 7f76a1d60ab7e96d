"""Typed `data` configs (conf/data/*.yaml): which dataset folder, which reader, which views, SfM settings."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from omegaconf import MISSING

from fruitsplat.capture import ViewSelection
from fruitsplat.domains import at_least, knob, random_seed
from fruitsplat.io.nerfstudio import LoadOptions
from fruitsplat.io.sfm import SfMOptions
from fruitsplat.io.video import VideoOptions


@dataclass
class ViewsConfig:
    """Which views of the dataset to use."""

    mode: ViewSelection = ViewSelection.all
    n: Optional[int] = knob(None, at_least(1))  # for first / random
    every: int = knob(1, at_least(1))  # for every
    seed: int = knob(0, random_seed)  # for random


@dataclass
class DataConfig(LoadOptions):
    """A dataset folder; `kind` picks the reader."""

    kind: str = MISSING  # folder | colmap | synthetic
    path: str = MISSING
    views: ViewsConfig = field(default_factory=ViewsConfig)


@dataclass
class SfMConfig(SfMOptions):
    run: bool = True  # run SfM when the folder has neither transforms.json nor a COLMAP model


@dataclass
class ColmapDataConfig(DataConfig):
    kind: str = "colmap"
    sfm: SfMConfig = field(default_factory=SfMConfig)
    video: VideoOptions = field(default_factory=VideoOptions)  # data.path=walk.mp4: which frames SfM gets


@dataclass
class SyntheticDataConfig(DataConfig):
    """The generated dataset of the root config's `scene`, `cameras` and `render`; `path` is set from the cache."""

    kind: str = "synthetic"
    path: str = ""
    cache_dir: str = "~/.cache/fruitsplat/synthetic"
