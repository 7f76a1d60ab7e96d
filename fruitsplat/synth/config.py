"""Typed configs of the procedural scene generator (conf/scene/*.yaml, `cameras`, `render`). Lengths in metres."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import List

from fruitsplat.synth.photo import PhotoParams


class FruitShape(str, Enum):
    sphere = "sphere"
    ellipsoid = "ellipsoid"  # semi-axes radius * axes
    pear = "pear"  # surface of revolution: wide body below, narrow neck above


@dataclass
class FruitParams:
    name: str = "apple"
    shape: FruitShape = FruitShape.sphere
    radius: float = 0.04  # nominal semi-axis along the fruit's long axis (z before tilting)
    radius_spread: float = 0.1  # relative standard deviation of the per-fruit size
    axes: List[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # semi-axes relative to radius
    count: int = 283  # fruit on the tree
    cluster_fraction: float = 0.3  # share of fruit grown in touching pairs and small clusters
    max_cluster: int = 4  # fruit per cluster at most
    inner_radius: float = 0.35  # fruit centres lie between this fraction of the crown and its surface
    colour_hsv: List[float] = field(default_factory=lambda: [0.0, 0.8, 0.75])  # hue in [0, 1)
    colour_spread: List[float] = field(default_factory=lambda: [0.03, 0.1, 0.1])  # per-fruit std of h, s, v
    max_tilt_deg: float = 30.0  # fruit hang roughly vertically


@dataclass
class TreeParams:
    trunk_height: float = 0.9  # ground to the crown's lower edge
    trunk_radius: float = 0.07
    crown_radii: List[float] = field(default_factory=lambda: [1.3, 1.3, 1.0])  # ellipsoid semi-axes
    crown_centre_height: float = 1.9  # z of the crown's centre
    branches: int = 7
    branch_radius: float = 0.035
    sub_branches: int = 2  # per main branch


@dataclass
class LeafParams:
    count: int = 9000  # the occlusion knob: light ~3000, heavy ~20000 for the default crown
    size: float = 0.07  # leaf length
    size_spread: float = 0.25
    inner_radius: float = 0.55  # foliage is densest in the outer shell of the crown
    colour_hsv: List[float] = field(default_factory=lambda: [0.28, 0.65, 0.45])
    colour_spread: List[float] = field(default_factory=lambda: [0.04, 0.12, 0.15])


@dataclass
class DistractorParams:
    fallen_fraction: float = 0.06  # fallen fruit on the ground, as a share of `fruit.count`
    fallen_spread: float = 1.3  # scatter radius of fallen fruit, relative to the crown's radius
    neighbour: bool = True  # a second tree with fruit, outside the region of interest
    neighbour_fruit_fraction: float = 0.3
    neighbour_distance: float = 5.0  # between trunks, in crown radii (horizontal)


@dataclass
class RowParams:
    """A hedgerow along x: `trees` trees whose crowns touch, instead of one free-standing tree."""

    trees: int = 0  # trees in the row (0: one free-standing tree); fruit.count is the mean per tree
    spacing: float = 1.6  # metres between neighbouring trunks; below the crown's width the crowns interleave
    jitter: float = 0.1  # trunk positions (share of the spacing), crown sizes and fruit counts vary this much
    neighbour_rows: float = 4.5  # metres to the rows on either side, seen behind the row (0: none)
    posts: bool = True  # a post at each end of the row and a wire along it


@dataclass
class SceneParams:
    """One fruit preset: the tree (or a row of them), its fruit, the foliage and the distractors."""

    seed: int = 0
    fruit: FruitParams = field(default_factory=FruitParams)
    tree: TreeParams = field(default_factory=TreeParams)
    leaves: LeafParams = field(default_factory=LeafParams)
    distractors: DistractorParams = field(default_factory=DistractorParams)
    row: RowParams = field(default_factory=RowParams)
    roi_margin: float = 0.1  # metres added around the crown for the region of interest
    ground_size: float = 80.0  # side of the square ground


class Placement(str, Enum):
    hemisphere = "hemisphere"  # random directions on the upper hemisphere (the paper's synthetic data)
    rings = "rings"  # rings at several heights around the tree (the paper's real capture)
    row_walk = "row_walk"  # a walk along one side of a row, a turn at its end, back along the other side


@dataclass
class CameraParams:
    n_views: int = 100
    placement: Placement = Placement.hemisphere
    resolution: int = 256  # image width in pixels
    aspect: float = 1.0  # width / height
    focal_mm: float = 35.0
    sensor_mm: float = 36.0  # sensor width
    distance: float = 0.0  # metres from the crown centre (row_walk: from the row's line); 0 = frame the crown (fill)
    fill: float = 0.8  # with distance=0: the crown's width (row_walk: the tree's height) covers this share of the image
    min_elevation_deg: float = 5.0
    max_elevation_deg: float = 60.0
    rings: int = 3  # for placement=rings
    height: float = 1.6  # placement=row_walk: camera height above the ground, metres (handheld 1.6, vehicle 2+)
    stride: float = 0.0  # placement=row_walk: metres walked between frames, so a longer row gets more (0: n_views)
    seed: int = 0


@dataclass
class RenderParams:
    supersample: int = 2  # rays per pixel side for RGB (masks, ids and depth use the pixel centre)
    shadows: bool = True
    sun_azimuth_deg: float = 35.0
    sun_elevation_deg: float = 55.0
    ambient: float = 0.35
    diffuse: float = 0.75
    min_visible_pixels: int = 4  # a fruit counts as seen in a view with at least this many pixels
    sky_horizon: List[float] = field(default_factory=lambda: [0.85, 0.9, 0.95])
    sky_zenith: List[float] = field(default_factory=lambda: [0.35, 0.55, 0.85])
    contact_sheet_views: int = 4
    sparse_points: int = 20000  # simulated SfM cloud written as sparse_pc.ply (0: none)
    sparse_noise_px: float = 0.5  # its reprojection error, pixels
    sparse_min_views: int = 2  # a point is kept when this many depth maps see it
    sparse_depth_tolerance: float = 0.01  # relative depth agreement that counts as "seen"
    photo: PhotoParams = field(default_factory=PhotoParams)  # render=photo: JPEG photos for the SfM path
