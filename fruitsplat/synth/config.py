"""Typed configs of the procedural scene generator (conf/scene/*.yaml, `cameras`, `render`). Lengths in metres."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import List

from fruitsplat.domains import at_least, between, fraction, knob, non_negative, open_fraction, positive, random_seed
from fruitsplat.synth.photo import PhotoParams

HSV = fraction("HSV components in [0, 1]")
HSV_SPREAD = fraction("HSV spreads in [0, 1]")


class FruitShape(str, Enum):
    sphere = "sphere"
    ellipsoid = "ellipsoid"  # semi-axes radius * axes
    pear = "pear"  # surface of revolution: wide body below, narrow neck above


@dataclass
class FruitParams:
    name: str = "apple"
    shape: FruitShape = FruitShape.sphere
    radius: float = knob(0.04, positive("a length > 0 in metres"))  # semi-axis along the fruit's long axis
    radius_spread: float = knob(0.1, fraction)  # relative standard deviation of the per-fruit size
    axes: List[float] = knob(factory=lambda: [1.0, 1.0, 1.0], items=positive("relative semi-axes > 0"))  # x radius
    count: int = knob(283, at_least(0))  # fruit on the tree
    cluster_fraction: float = knob(0.3, fraction)  # share of fruit grown in touching pairs and small clusters
    max_cluster: int = knob(4, at_least(1))  # fruit per cluster at most
    colour_hsv: List[float] = knob(factory=lambda: [0.0, 0.8, 0.75], items=HSV)  # hue in [0, 1)
    colour_spread: List[float] = knob(factory=lambda: [0.03, 0.1, 0.1], items=HSV_SPREAD)  # per-fruit std of h, s, v


@dataclass
class TreeParams:
    trunk_height: float = knob(0.9, positive("a length > 0 in metres"))  # ground to the crown's lower edge
    trunk_radius: float = knob(0.07, positive("a length > 0 in metres"))
    # ellipsoid semi-axes
    crown_radii: List[float] = knob(factory=lambda: [1.3, 1.3, 1.0], items=positive("lengths > 0 in metres"))
    crown_centre_height: float = knob(1.9, positive("a height > 0 in metres"))  # z of the crown's centre
    branches: int = knob(7, at_least(0))
    branch_radius: float = knob(0.035, positive("a length > 0 in metres"))


@dataclass
class LeafParams:
    count: int = knob(9000, at_least(0))  # the occlusion knob: light ~3000, heavy ~20000 for the default crown
    size: float = knob(0.07, positive("a length > 0 in metres"))  # leaf length
    colour_hsv: List[float] = knob(factory=lambda: [0.28, 0.65, 0.45], items=HSV)
    colour_spread: List[float] = knob(factory=lambda: [0.04, 0.12, 0.15], items=HSV_SPREAD)


@dataclass
class DistractorParams:
    fallen_fraction: float = knob(0.06, fraction)  # fallen fruit on the ground, as a share of `fruit.count`
    neighbour: bool = True  # a second tree with fruit, outside the region of interest
    neighbour_fruit_fraction: float = knob(0.3, fraction)


@dataclass
class RowParams:
    """A hedgerow along x: `trees` trees whose crowns touch, instead of one free-standing tree."""

    # trees in the row (0: one free-standing tree); fruit.count is the mean per tree
    trees: int = knob(0, at_least(0)("an integer >= 0 (0: one free-standing tree)"))
    # metres between neighbouring trunks; below the crown's width the crowns interleave
    spacing: float = knob(1.6, positive("metres > 0"))
    # trunk positions (share of the spacing), crown sizes and fruit counts vary this much
    jitter: float = knob(0.1, fraction)
    # metres to the rows on either side, seen behind the row (0: none)
    neighbour_rows: float = knob(4.5, non_negative("metres >= 0 (0: none)"))
    posts: bool = True  # a post at each end of the row and a wire along it


@dataclass
class SceneParams:
    """One fruit preset: the tree (or a row of them), its fruit, the foliage and the distractors."""

    seed: int = knob(0, random_seed)
    fruit: FruitParams = field(default_factory=FruitParams)
    tree: TreeParams = field(default_factory=TreeParams)
    leaves: LeafParams = field(default_factory=LeafParams)
    distractors: DistractorParams = field(default_factory=DistractorParams)
    row: RowParams = field(default_factory=RowParams)


class Placement(str, Enum):
    hemisphere = "hemisphere"  # random directions on the upper hemisphere (the paper's synthetic data)
    rings = "rings"  # rings at several heights around the tree (the paper's real capture)
    row_walk = "row_walk"  # a walk along one side of a row, a turn at its end, back along the other side


@dataclass
class CameraParams:
    n_views: int = knob(100, at_least(1))
    placement: Placement = Placement.hemisphere
    resolution: int = knob(256, at_least(16)("pixels >= 16"))  # image width in pixels
    aspect: float = knob(1.0, positive("width / height > 0"))
    focal_mm: float = knob(35.0, positive("millimetres > 0"))  # on a full-frame sensor, 36 mm wide (SENSOR_MM)
    # metres from the crown centre (row_walk: from the row's line); 0 = frame the crown (fill)
    distance: float = knob(0.0, non_negative("a distance >= 0 (0: fit the crown)"))
    # with distance=0: the crown's width (row_walk: the tree's height) covers this share of the image
    fill: float = knob(0.8, open_fraction)
    min_elevation_deg: float = knob(5.0, between(-90, 90)("degrees in [-90, 90]"))
    max_elevation_deg: float = knob(60.0, between(-90, 90)("degrees in [-90, 90]"))
    rings: int = knob(3, at_least(1))  # for placement=rings
    # placement=row_walk: camera height above the ground, metres (handheld 1.6, vehicle 2+)
    height: float = knob(1.6, positive("metres > 0"))
    # placement=row_walk: metres walked between frames, so a longer row gets more (0: n_views)
    stride: float = knob(0.0, non_negative("metres >= 0 (0: cameras.n_views frames)"))
    seed: int = knob(0, random_seed)


@dataclass
class RenderParams:
    """How the scene is rendered; the light and sky are constants of synth/render.py."""

    supersample: int = knob(2, at_least(1))  # rays per pixel side for RGB (masks, ids and depth use the pixel centre)
    shadows: bool = True
    min_visible_pixels: int = knob(4, at_least(1))  # a fruit counts as seen in a view with at least this many pixels
    sparse_points: int = knob(20000, at_least(0))  # simulated SfM cloud written as sparse_pc.ply (0: none)
    photo: PhotoParams = field(default_factory=PhotoParams)  # render=photo: JPEG photos for the SfM path
