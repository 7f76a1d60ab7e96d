# Photos with a COLMAP model (sparse/0 or sparse/, binary or text), or unposed photos in images/ (SfM runs).
defaults:
  - colmap_schema

kind: colmap
path: ???
downscale: 1
resolution: auto     # photos: the long side at which a fruit spans resolution_auto.fruit_radius_px (or a number, or null)
# resolution_auto: .fruit_radius_px, .min_long_side, .max_long_side, .without_masks (defaults in
# fruitsplat.io.resolution.ResolutionOptions); auto measures the dataset's masks, or segment=files' segment.path
undistort: true
masks: true
roi: null
roi_camera_fraction: 0.5
# frame: data.frame.mode=auto|canonical|input, .up=auto|cameras|ground, .roi_visible_fraction, ... (defaults in
# fruitsplat.orient.FrameOptions): without an ROI the run works in a canonical frame found from the data
views:
  mode: all
  n: null
  every: 1
  seed: 0
sfm:
  run: true                  # reconstruct when neither transforms.json nor a model exists
  matcher: exhaustive        # exhaustive | sequential
  sequential_overlap: 10
  camera_model: SIMPLE_RADIAL
  single_camera: true
  intrinsics: null           # [fx, fy, cx, cy] in pixels: fixed PINHOLE intrinsics
  max_image_size: 1600
  max_num_features: 4096     # per image; exhaustive matching grows with its square (6.5 min for 100 photos)
  min_registered_fraction: 0.8
  abs_pose_min_num_inliers: 15   # COLMAP registers an image with this many pose inliers (COLMAP's own: 30)
  abs_pose_min_inlier_ratio: 0.1 # at this share of its matches (COLMAP's own: 0.25); foliage repeats itself
  seed: 0
  num_threads: -1
