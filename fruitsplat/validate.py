"""A composed config -> nothing, or one ConfigError naming the first key whose value is outside its domain.

Run before any stage, so a value that would spin for minutes, end in a traceback deep inside a library or
silently count nothing fails at once with the key and what it takes. The rules are the domains of the keys,
not tunings: `fruit.radius` must be a length, a threshold a fraction, a count of steps at least one.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable

from fruitsplat.errors import ConfigError


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def positive(v) -> bool:
    return _number(v) and v > 0


def non_negative(v) -> bool:
    return _number(v) and v >= 0


def fraction(v) -> bool:
    return _number(v) and 0 <= v <= 1


def open_fraction(v) -> bool:
    return _number(v) and 0 < v < 1


def at_least(n: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= n


def odd_at_least(n: int) -> Callable[[Any], bool]:
    return lambda v: at_least(n)(v) and v % 2 == 1


def between(lo: float, hi: float) -> Callable[[Any], bool]:
    return lambda v: _number(v) and lo <= v <= hi


def int_between(lo: int, hi: int) -> Callable[[Any], bool]:
    return lambda v: at_least(lo)(v) and v <= hi


def finite(v) -> bool:
    return _number(v)


def percentile(v) -> bool:
    return _number(v) and 0 <= v <= 100


def device(v) -> bool:
    return isinstance(v, str) and re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", v) is not None


def roi(v) -> bool:
    if not isinstance(v, (list, tuple)) or len(v) != 6 or not all(_number(x) for x in v):
        return False
    return all(hi > lo for lo, hi in zip(v[:3], v[3:]))


def resolution(v) -> bool:
    if isinstance(v, str):
        return v == "auto" or (v.isdigit() and int(v) >= 16)
    return at_least(16)(v)


@dataclass(frozen=True)
class Rule:
    pattern: str  # a dotted key; `*` stands for one level (any name or list index)
    check: Callable[[Any], bool]
    expected: str
    optional: bool = False  # null is allowed (it means "unknown" or "derive it")


RULES = (
    Rule("device", device, "auto, cpu, cuda, cuda:N or mps"),
    Rule("seed", at_least(0), "an integer >= 0"),
    Rule("lock_wait_s", non_negative, "seconds >= 0 (0: wait without end)"),
    Rule("holdout_every", lambda v: v == 0 or at_least(2)(v),
         "0 (no held-out views) or an integer >= 2 (1 would hold out every view, leaving none to train on)"),
    Rule("threads", at_least(0), "an integer >= 0 (0: torch's default)"),
    Rule("record_images", at_least(0), "an integer >= 0"),
    # data
    Rule("data.downscale", at_least(1), "an integer >= 1"),
    Rule("data.resolution", resolution, "a long side in pixels >= 16, auto, or null", optional=True),
    Rule("data.roi", roi, "[xmin, ymin, zmin, xmax, ymax, zmax] with each max > its min (a box of positive "
         "volume)", optional=True),
    Rule("data.roi.*", finite, "finite coordinates"),
    Rule("data.roi_camera_fraction", positive, "a number > 0"),
    Rule("data.views.n", at_least(1), "an integer >= 1", optional=True),
    Rule("data.views.every", at_least(1), "an integer >= 1"),
    Rule("data.resolution_auto.fruit_radius_px", positive, "pixels > 0"),
    Rule("data.resolution_auto.min_long_side", at_least(16), "pixels >= 16"),
    Rule("data.resolution_auto.max_long_side", at_least(16), "pixels >= 16"),
    Rule("data.resolution_auto.views", at_least(1), "an integer >= 1"),
    Rule("data.frame.ground_max_angle_deg", lambda v: _number(v) and 0 < v <= 90, "degrees in (0, 90]"),
    Rule("data.frame.ground_inlier_distance", positive, "a number > 0"),
    Rule("data.frame.ground_min_fraction", open_fraction, "a fraction in (0, 1)"),
    Rule("data.frame.ransac_iterations", at_least(1), "an integer >= 1"),
    Rule("data.frame.roi_visible_fraction", fraction, "a fraction in [0, 1]"),
    Rule("data.frame.roi_grid", at_least(2), "an integer >= 2"),
    Rule("data.sfm.min_registered_fraction", fraction, "a fraction in [0, 1]"),
    Rule("data.sfm.max_image_size", at_least(16), "pixels >= 16"),
    Rule("data.sfm.sequential_overlap", at_least(1), "an integer >= 1 (neighbours matched per image)"),
    Rule("data.sfm.spatial_neighbours", at_least(1), "an integer >= 1 (nearest photos matched per photo)"),
    Rule("data.sfm.intrinsics", lambda v: isinstance(v, (list, tuple)) and len(v) == 4 and all(positive(x) for x in v),
         "[fx, fy, cx, cy] in pixels, each > 0, or null", optional=True),
    Rule("data.sfm.intrinsics.*", positive, "pixels > 0"),
    Rule("data.sfm.max_num_features", at_least(16), "an integer >= 16"),
    Rule("data.sfm.retry_max_num_features", at_least(16), "an integer >= 16, or null (no second try)", optional=True),
    Rule("data.sfm.abs_pose_min_num_inliers", at_least(3), "an integer >= 3"),
    Rule("data.sfm.abs_pose_min_inlier_ratio", open_fraction, "a fraction in (0, 1)"),
    Rule("data.sfm.seed", at_least(0), "an integer >= 0"),
    Rule("data.sfm.num_threads", lambda v: at_least(-1)(v) and v != 0, "an integer >= 1, or -1 (all cores)"),
    Rule("data.resolution_auto.without_masks", at_least(16), "pixels >= 16"),
    Rule("data.resolution_auto.min_blob_area_px", at_least(1), "pixels >= 1"),
    Rule("data.frame.roi_ground_clearance", non_negative, "a share of the camera distance >= 0"),
    Rule("data.frame.roi_cut_density", fraction, "a fraction in [0, 1]"),
    Rule("data.frame.seed", at_least(0), "an integer >= 0"),
    Rule("data.views.seed", at_least(0), "an integer >= 0"),
    Rule("data.video.spacing", open_fraction, "a share of the image width in (0, 1)"),
    Rule("data.video.candidates", lambda v: _number(v) and 0 < v <= 1, "a fraction in (0, 1]"),
    # synthetic scene and cameras
    Rule("scene.fruit.radius", positive, "a length > 0 in metres"),
    Rule("scene.fruit.count", at_least(0), "an integer >= 0"),
    Rule("scene.fruit.axes.*", positive, "relative semi-axes > 0"),
    Rule("scene.leaves.count", at_least(0), "an integer >= 0"),
    Rule("scene.leaves.size", positive, "a length > 0 in metres"),
    Rule("scene.tree.crown_radii.*", positive, "lengths > 0 in metres"),
    Rule("scene.seed", at_least(0), "an integer >= 0"),
    Rule("scene.row.trees", at_least(0), "an integer >= 0 (0: one free-standing tree)"),
    Rule("scene.row.spacing", positive, "metres > 0"),
    Rule("scene.row.jitter", fraction, "a fraction in [0, 1]"),
    Rule("scene.row.neighbour_rows", non_negative, "metres >= 0 (0: none)"),
    Rule("cameras.height", positive, "metres > 0"),
    Rule("render.photo.gps_noise_m", non_negative, "metres >= 0 (0: no GPS)"),
    Rule("cameras.stride", non_negative, "metres >= 0 (0: cameras.n_views frames)"),
    # rows
    Rule("row.trees", at_least(1), "an integer >= 1, or null (find the trees)", optional=True),
    Rule("row.spacing_m", positive, "a length > 0, or null", optional=True),
    Rule("row.tree", at_least(0), "a tree id >= 0 of row.layout, or null", optional=True),
    Rule("row.margin", fraction, "a share of the trunk spacing in [0, 1]"),
    Rule("row.min_view_share", fraction, "a fraction in [0, 1]"),
    Rule("scene.fruit.radius_spread", fraction, "a fraction in [0, 1]"),
    Rule("scene.fruit.cluster_fraction", fraction, "a fraction in [0, 1]"),
    Rule("scene.fruit.max_cluster", at_least(1), "an integer >= 1"),
    Rule("scene.fruit.inner_radius", fraction, "a share of the crown radius in [0, 1]"),
    Rule("scene.*.colour_hsv.*", fraction, "HSV components in [0, 1]"),
    Rule("scene.*.colour_spread.*", fraction, "HSV spreads in [0, 1]"),
    Rule("scene.fruit.max_tilt_deg", between(0, 90), "degrees in [0, 90]"),
    Rule("scene.tree.trunk_height", positive, "a length > 0 in metres"),
    Rule("scene.tree.trunk_radius", positive, "a length > 0 in metres"),
    Rule("scene.tree.crown_centre_height", positive, "a height > 0 in metres"),
    Rule("scene.tree.branches", at_least(0), "an integer >= 0"),
    Rule("scene.tree.branch_radius", positive, "a length > 0 in metres"),
    Rule("scene.tree.sub_branches", at_least(0), "an integer >= 0"),
    Rule("scene.leaves.size_spread", fraction, "a fraction in [0, 1]"),
    Rule("scene.leaves.inner_radius", fraction, "a share of the crown radius in [0, 1]"),
    Rule("scene.distractors.fallen_fraction", fraction, "a fraction in [0, 1]"),
    Rule("scene.distractors.fallen_spread", positive, "a multiple of the crown radius > 0"),
    Rule("scene.distractors.neighbour_fruit_fraction", fraction, "a fraction in [0, 1]"),
    Rule("scene.distractors.neighbour_distance", positive, "a distance > 0 in metres"),
    Rule("scene.roi_margin", non_negative, "a length >= 0 in metres"),
    Rule("scene.ground_size", positive, "a length > 0 in metres"),
    Rule("cameras.min_elevation_deg", between(-90, 90), "degrees in [-90, 90]"),
    Rule("cameras.max_elevation_deg", between(-90, 90), "degrees in [-90, 90]"),
    Rule("cameras.seed", at_least(0), "an integer >= 0"),
    Rule("render.sun_azimuth_deg", finite, "degrees"),
    Rule("render.sun_elevation_deg", between(-90, 90), "degrees in [-90, 90]"),
    Rule("render.ambient", non_negative, "a number >= 0"),
    Rule("render.diffuse", non_negative, "a number >= 0"),
    Rule("render.sky_horizon.*", fraction, "RGB in [0, 1]"),
    Rule("render.sky_zenith.*", fraction, "RGB in [0, 1]"),
    Rule("render.contact_sheet_views", at_least(0), "an integer >= 0"),
    Rule("render.sparse_noise_px", non_negative, "pixels >= 0"),
    Rule("render.sparse_min_views", at_least(2), "an integer >= 2 (a point needs two views)"),
    Rule("render.sparse_depth_tolerance", positive, "a relative depth > 0"),
    Rule("render.photo.exposure_jitter", fraction, "a fraction in [0, 1]"),
    Rule("render.photo.white_balance_jitter", fraction, "a fraction in [0, 1]"),
    Rule("render.photo.motion_blur_px", non_negative, "pixels >= 0"),
    Rule("render.photo.k1", between(-0.5, 0.5), "a radial distortion in [-0.5, 0.5]"),
    Rule("render.photo.rotated_fraction", fraction, "a fraction in [0, 1]"),
    Rule("render.photo.seed", at_least(0), "an integer >= 0"),
    Rule("cameras.n_views", at_least(1), "an integer >= 1"),
    Rule("cameras.resolution", at_least(16), "pixels >= 16"),
    Rule("cameras.aspect", positive, "width / height > 0"),
    Rule("cameras.focal_mm", positive, "millimetres > 0"),
    Rule("cameras.sensor_mm", positive, "millimetres > 0"),
    Rule("cameras.distance", non_negative, "a distance >= 0 (0: fit the crown)"),
    Rule("cameras.fill", open_fraction, "a fraction in (0, 1)"),
    Rule("cameras.rings", at_least(1), "an integer >= 1"),
    Rule("render.supersample", at_least(1), "an integer >= 1"),
    Rule("render.min_visible_pixels", at_least(1), "an integer >= 1"),
    Rule("render.sparse_points", at_least(0), "an integer >= 0"),
    Rule("render.photo.width", at_least(16), "pixels >= 16"),
    Rule("render.photo.height", at_least(16), "pixels >= 16"),
    Rule("render.photo.jpeg_quality", lambda v: at_least(1)(v) and v <= 100, "an integer in [1, 100]"),
    # the fruit being counted
    Rule("fruit.radius", positive, "a length > 0 in the input frame's units, or null to measure it", optional=True),
    Rule("fruit.size_m", positive, "the fruit's long diameter in metres (> 0), or null", optional=True),
    Rule("fruit.axes.*", positive, "relative semi-axes > 0"),
    Rule("fruit.colour.hue.*.*", between(0, 360), "hue bounds in degrees [0, 360]"),
    Rule("fruit.colour.saturation.*", fraction, "saturation bounds in [0, 1]"),
    Rule("fruit.colour.value.*", fraction, "value bounds in [0, 1]"),
    Rule("fruit.size_spread", fraction, "a fraction in [0, 1]"),
    Rule("fruit.estimate.views", at_least(1), "an integer >= 1"),
    Rule("fruit.estimate.min_area_px", at_least(1), "pixels >= 1"),
    Rule("fruit.estimate.bandwidth", positive, "a number > 0"),
    Rule("fruit.estimate.max_blobs_per_view", at_least(1), "an integer >= 1"),
    # export
    Rule("export.voxel_size", non_negative, "a length >= 0 (0: from the fruit radius)"),
    Rule("export.voxels_per_radius", positive, "a number > 0"),
    Rule("export.fruit_threshold", fraction, "a probability in [0, 1]"),
    Rule("export.density_threshold", non_negative, "a number >= 0"),
    Rule("export.chunk_points", at_least(1), "an integer >= 1"),
    Rule("export.brick_voxels", at_least(1), "an integer >= 1"),
    Rule("export.max_grid_points", at_least(1), "an integer >= 1"),
    Rule("export.diagnostic_points", at_least(0), "an integer >= 0"),
    # count
    Rule("count.max_voxels_per_radius", positive, "a number > 0"),
    Rule("count.outlier_radius_voxels", positive, "a number > 0"),
    Rule("count.outlier_radius", non_negative, "a length >= 0 (0: derived)"),
    Rule("count.outlier_fill", fraction, "a fraction in [0, 1]"),
    Rule("count.outlier_min_neighbours", at_least(0), "an integer >= 0"),
    Rule("count.dbscan_eps_voxels", positive, "a number > 0"),
    Rule("count.dbscan_eps", non_negative, "a length >= 0 (0: derived)"),
    Rule("count.dbscan_min_samples", at_least(1), "an integer >= 1"),
    Rule("count.merge_radii", non_negative, "a number >= 0"),
    Rule("count.merge_distance", non_negative, "a length >= 0 (0: derived)"),
    Rule("count.merge_max_extent_radii", positive, "a number > 0"),
    Rule("count.volume_voxel_radii", positive, "a number > 0"),
    Rule("count.multi_volume_ratio", positive, "a number > 0"),
    Rule("count.multi_extent_radii", positive, "a number > 0"),
    Rule("count.prune_volume_ratio", non_negative, "a number >= 0"),
    Rule("count.min_points", at_least(1), "an integer >= 1"),
    Rule("count.keep_seen_volume_ratio", non_negative, "a share of the template's volume >= 0"),
    Rule("count.keep_seen_share_solid", non_negative, "a multiple of the single fruit's view share >= 0 (0: off)"),
    Rule("count.keep_seen_share_surface", non_negative, "a multiple of the single fruit's view share >= 0 (0: off)"),
    Rule("count.max_k", at_least(1), "an integer >= 1"),
    Rule("count.min_separation_radii", non_negative, "a number >= 0"),
    Rule("count.min_separation_radii_solid", non_negative, "a number >= 0"),
    Rule("count.hausdorff_percentile", percentile, "a percentile in [0, 100]"),
    Rule("count.tie_voxels", non_negative, "a number >= 0"),
    Rule("count.split_gain_solid", non_negative, "a number >= 0 (0: the tie margin only)"),
    Rule("count.split_gain_surface", non_negative, "a number >= 0 (0: the tie margin only)"),
    Rule("count.instance_min_pairs", at_least(1), "an integer >= 1 (pairs showing one fruit)"),
    Rule("count.instance_prior_views", positive, "a number of views > 0 (pairs no view shows together need it)"),
    Rule("count.workers", at_least(0), "an integer >= 0 (0: one per CPU)"),
    Rule("count.estimate_min_points", at_least(1), "an integer >= 1"),
    Rule("count.instance_core", fraction, "a fraction in [0, 1]"),
    Rule("count.instance_max_id_area", positive, "a share of the fruit's area > 0"),
    # backends (keys a backend lacks are skipped)
    Rule("backend.steps", at_least(0), "an integer >= 0"),  # >= 1 for a backend that trains: validate_config
    Rule("backend.eval_every", at_least(0), "an integer >= 0 (0: never)"),
    Rule("backend.eval_views", at_least(1), "an integer >= 1"),
    Rule("backend.checkpoint_every", at_least(0), "an integer >= 0 (0: never)"),
    Rule("backend.threads", at_least(0), "an integer >= 0"),
    Rule("backend.seed", at_least(0), "an integer >= 0"),
    Rule("backend.fruit_share", fraction, "a fraction in [0, 1]"),
    Rule("backend.init_alpha", open_fraction, "an alpha in (0, 1)"),
    Rule("backend.init_alpha_unseeded", open_fraction, "an alpha in (0, 1)"),
    Rule("backend.sfm_init_alpha", lambda v: fraction(v) and v < 1, "an alpha in [0, 1) (0: no solid start)"),
    Rule("backend.fog_condense_at", lambda v: fraction(v) and v < 1, "a share of the fit in [0, 1) (0: never)"),
    Rule("backend.fog_condense_ratio", positive, "a multiple of the fog's start alpha > 0"),
    Rule("backend.mask_init_share", fraction, "a share of the views in [0, 1] (0: off)"),
    Rule("backend.mask_init_dilate", at_least(0), "an integer >= 0 (grid cells)"),
    Rule("backend.mask_init_grow_below", non_negative, "a number of whole fruit >= 0 (0: every part grows)"),
    Rule("backend.full_res_passes", non_negative, "passes >= 0 (0: backend.steps as given)"),
    Rule("backend.fruit_weight", non_negative, "a weight >= 0"),
    Rule("backend.schedule.*.from_fraction", fraction, "a fraction of the steps in [0, 1]"),
    Rule("backend.schedule.*.downscale", at_least(1), "an integer >= 1"),
    Rule("backend.schedule.*.crop", at_least(0), "pixels >= 0 (0: whole views)"),
    Rule("backend.lr.*", positive, "a learning rate > 0"),
    Rule("backend.init.n_box", at_least(1), "an integer >= 1"),
    Rule("backend.init.n_background", at_least(0), "an integer >= 0"),
    Rule("backend.init.opacity", open_fraction, "an opacity in (0, 1)"),
    Rule("backend.init.mask_init_share", fraction, "a share of the views in [0, 1] (0: off)"),
    Rule("backend.densify.max_gaussians", at_least(1), "an integer >= 1"),
    Rule("backend.densify.cap_side", at_least(0), "pixels >= 0 (0: max_gaussians at any image size)"),
    Rule("backend.densify.every", at_least(1), "an integer >= 1"),
    Rule("backend.densify.stop_fraction", fraction, "a fraction of the steps in [0, 1]"),
    Rule("backend.densify.fruit_agreement", fraction, "a fraction in [0, 1]"),
    Rule("backend.densify.fruit_room", fraction, "a fraction in [0, 1]"),
    Rule("backend.densify.fruit_overflow", non_negative, "a fraction of max_gaussians >= 0"),
    Rule("backend.densify.overflow_per_edge", non_negative, "a number of Gaussians >= 0"),
    Rule("backend.densify.prune_opacity", fraction, "an opacity in [0, 1]"),
    Rule("backend.raster.alpha_min", open_fraction, "an opacity in (0, 1)"),
    Rule("backend.raster.alpha_max", open_fraction, "an opacity in (0, 1)"),
    Rule("backend.raster.kernel", lambda v: v in ("auto", "torch", "c"), "one of auto, torch, c"),
    Rule("backend.grid_kernel", lambda v: v in ("auto", "torch", "c"), "one of auto, torch, c"),
    Rule("backend.query_kernel", lambda v: v in ("auto", "torch", "c"), "one of auto, torch, c"),
    Rule("backend.rays_per_step", at_least(1), "an integer >= 1"),
    Rule("backend.ray_passes", non_negative, "passes >= 0 (0: backend.steps and rays_per_step as given)"),
    Rule("backend.samples_per_ray", at_least(2), "an integer >= 2"),
    Rule("backend.lr_grid", positive, "a learning rate > 0"),
    Rule("backend.lr_mlp", positive, "a learning rate > 0"),
    Rule("backend.density_res", at_least(2), "an integer >= 2"),
    Rule("backend.color_res", at_least(2), "an integer >= 2"),
    Rule("backend.fruit_res", at_least(2), "an integer >= 2"),
    Rule("backend.occupancy_res", at_least(2), "an integer >= 2"),
    Rule("backend.fruit_dilate_radii", non_negative, "a number of fruit radii >= 0"),
    Rule("backend.box_scale", positive, "a multiple of the ROI > 0"),
    Rule("backend.box_below", non_negative, "a share of the ROI's height >= 0"),
    Rule("backend.color_channels", at_least(1), "an integer >= 1"),
    Rule("backend.fruit_channels", at_least(1), "an integer >= 1"),
    Rule("backend.hidden", at_least(1), "an integer >= 1"),
    Rule("backend.fruit_hidden", at_least(1), "an integer >= 1"),
    Rule("backend.sfm_init_dilate", at_least(0), "an integer >= 0 (grid cells)"),
    Rule("backend.sfm_init_min_points", at_least(0), "an integer >= 0"),
    Rule("backend.lr_decay", lambda v: _number(v) and 0 < v <= 1, "a final share of the learning rate in (0, 1]"),
    Rule("backend.occupancy_every", at_least(1), "an integer >= 1"),
    Rule("backend.occupancy_warmup", at_least(0), "an integer >= 0"),
    Rule("backend.occupancy_threshold", open_fraction, "an opacity in (0, 1)"),
    Rule("backend.min_transmittance", open_fraction, "a transmittance in (0, 1)"),
    Rule("backend.weight_threshold", fraction, "a weight in [0, 1]"),
    Rule("backend.distortion_weight", non_negative, "a weight >= 0"),
    Rule("backend.tv_weight", non_negative, "a weight >= 0"),
    Rule("backend.tv_every", at_least(1), "an integer >= 1"),
    Rule("backend.outer_res", lambda v: v == 0 or at_least(2)(v), "an integer >= 2, or 0 (no outer grid)"),
    Rule("backend.outer_samples", at_least(0), "an integer >= 0"),
    Rule("backend.outer_far", lambda v: _number(v) and v > 1, "a distance > 1 in ROI half-extents"),
    Rule("backend.background_logit", finite, "a finite logit"),
    Rule("backend.chunk_rays", at_least(1), "an integer >= 1"),
    Rule("backend.chunk_points", at_least(1), "an integer >= 1"),
    Rule("backend.sh_degree", int_between(0, 3), "an integer in [0, 3]"),
    Rule("backend.sh_every", at_least(1), "an integer >= 1"),
    Rule("backend.init.box_scale", positive, "a multiple of the ROI > 0"),
    Rule("backend.init.box_below", non_negative, "a share of the ROI's height >= 0"),
    Rule("backend.init.background_radius", lambda v: _number(v) and v > 1, "a multiple of the ROI > 1"),
    Rule("backend.init.scale_neighbours", at_least(1), "an integer >= 1"),
    Rule("backend.init.colour_views", at_least(1), "an integer >= 1"),
    Rule("backend.densify.start", at_least(0), "an integer >= 0"),
    Rule("backend.densify.grad_threshold", positive, "a gradient > 0"),
    Rule("backend.densify.small_scale", positive, "a share of the scene > 0"),
    Rule("backend.densify.prune_scale", positive, "a share of the scene > 0"),
    Rule("backend.densify.reset_every", at_least(0), "an integer >= 0 (0: never)"),
    Rule("backend.densify.reset_opacity", open_fraction, "an opacity in (0, 1)"),
    # the compositing kernel keeps B x B pixels of every channel per thread: bounded so no block exhausts memory
    Rule("backend.raster.block", int_between(1, 64), "pixels per block side, an integer in [1, 64]"),
    Rule("backend.raster.low_pass", non_negative, "pixels^2 >= 0"),
    Rule("backend.raster.near", positive, "a depth > 0"),
    Rule("backend.raster.t_min", open_fraction, "a transmittance in (0, 1)"),
    Rule("backend.raster.fov_clamp", lambda v: _number(v) and v >= 1, "a multiple of the half field of view >= 1"),
    Rule("backend.raster.depth_stage", at_least(1), "an integer >= 1"),
    Rule("backend.ssim_weight", fraction, "a weight in [0, 1]"),
    Rule("backend.ssim_window", odd_at_least(3), "an odd integer >= 3 (pixels)"),
    Rule("backend.background.*", fraction, "RGB in [0, 1]"),
    Rule("backend.query_cutoff", positive, "standard deviations > 0"),
    Rule("backend.query_chunk", at_least(1), "an integer >= 1"),
    Rule("backend.query_cell_scale", positive, "a share of the median Gaussian's box > 0"),
    Rule("backend.query_max_cells", at_least(1), "an integer >= 1"),
    Rule("backend.query_level_factor", at_least(2), "an integer >= 2"),
    Rule("backend.samples_per_radius", positive, "a number > 0"),
    Rule("backend.min_views", at_least(1), "an integer >= 1"),
    Rule("backend.depth_tolerance", positive, "a relative depth > 0"),
    Rule("backend.margin_radii", non_negative, "a number of fruit radii >= 0"),
    # segmenters (keys a segmenter lacks are skipped)
    Rule("segment.blur_fraction", non_negative, "a share of the fruit's radius >= 0"),
    Rule("segment.open_fraction", non_negative, "a share of the fruit's radius >= 0"),
    Rule("segment.close_fraction", non_negative, "a share of the fruit's radius >= 0"),
    Rule("segment.min_area_fraction", fraction, "a share of the image in [0, 1]"),
    Rule("segment.base_channels", at_least(1), "an integer >= 1"),
    Rule("segment.depth", int_between(1, 8), "an integer in [1, 8]"),
    Rule("segment.tile", at_least(16), "pixels >= 16"),
    Rule("segment.overlap", at_least(0), "pixels >= 0"),
    Rule("segment.threshold", fraction, "a probability in [0, 1]"),
    Rule("segment.train.seeds.*", at_least(0), "scene seeds >= 0"),
    Rule("segment.train.n_views", at_least(1), "an integer >= 1"),
    Rule("segment.train.steps", at_least(1), "an integer >= 1"),
    Rule("segment.train.batch", at_least(1), "an integer >= 1"),
    Rule("segment.train.crop", at_least(16), "pixels >= 16"),
    Rule("segment.train.lr", positive, "a learning rate > 0"),
    Rule("segment.train.weight_decay", non_negative, "a number >= 0"),
    Rule("segment.train.positive_weight", non_negative, "a weight >= 0 (0: from the fruit share)"),
    Rule("segment.train.seed", at_least(0), "an integer >= 0"),
    Rule("segment.box_threshold", fraction, "a score in [0, 1]"),
    Rule("segment.text_threshold", fraction, "a score in [0, 1]"),
    Rule("segment.max_area_fraction", fraction, "a share of the image in [0, 1]"),
    Rule("segment.max_boxes", at_least(1), "an integer >= 1"),
)


def leaves(node, prefix: str = ""):
    """(dotted key, value) of every leaf of a nested dict/list, lists' items under their index."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from leaves(v, f"{prefix}{k}.")
    elif isinstance(node, (list, tuple)):
        yield prefix[:-1], node  # the list itself (data.roi), then its items
        for i, v in enumerate(node):
            yield from leaves(v, f"{prefix}{i}.")
    else:
        yield prefix[:-1], node


def _matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("."), key.split(".")
    return len(p) == len(k) and all(a == "*" or a == b for a, b in zip(p, k))


def validate_values(tree: dict, rules=RULES) -> None:
    """Check every leaf of a plain config tree against the rules its key matches; the first failure raises."""
    for key, value in leaves(tree):
        for rule in rules:
            if not _matches(rule.pattern, key):
                continue
            if value is None and rule.optional:
                continue
            if not rule.check(value):
                raise ConfigError(f"{key}={value!r}: expected {rule.expected}")


def validate_config(conf) -> None:
    """The structured config of a run (FruitsplatConfig) or of the generator (SynthConfig)."""
    from fruitsplat.io.images import plain

    tree = plain(conf)
    rules = RULES
    backend = tree.get("backend") or {}
    if "steps" in backend:
        from fruitsplat.backends import registered

        # a backend that trains takes >= 1 step; one whose own default is 0 (the oracle) reads, never trains
        kind = registered().get(backend.get("name"))
        least = 0 if kind is not None and kind.config_type().steps == 0 else 1
        rules = (*RULES, Rule("backend.steps", at_least(least), f"an integer >= {least}"))
    validate_values(tree, rules)
    export = tree.get("export") or {}
    if export.get("density_mode") in ("radius", "alpha") and not open_fraction(export.get("density_threshold")):
        raise ConfigError(f"export.density_threshold={export['density_threshold']!r}: expected an opacity in (0, 1) "
                          f"with export.density_mode={export['density_mode']}")
    raster = backend.get("raster") or {}
    if "alpha_min" in raster and "alpha_max" in raster and not raster["alpha_min"] < raster["alpha_max"]:
        raise ConfigError(f"backend.raster.alpha_min={raster['alpha_min']}: expected a value below "
                          f"backend.raster.alpha_max={raster['alpha_max']}")
    auto = (tree.get("data") or {}).get("resolution_auto") or {}
    if auto and auto["min_long_side"] > auto["max_long_side"]:
        raise ConfigError(f"data.resolution_auto.min_long_side={auto['min_long_side']} is above "
                          f"data.resolution_auto.max_long_side={auto['max_long_side']}")
