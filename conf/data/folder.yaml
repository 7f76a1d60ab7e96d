# A dataset in the FruitNeRF / nerfstudio layout: transforms.json, images/, semantics/ (optional).
defaults:
  - folder_schema

kind: folder
path: ???            # the dataset folder (required)
downscale: 1         # use images_<d>/ when present, else resize on load (area average)
resolution: null     # long side of the working images in pixels | auto: a fruit spans resolution_auto.fruit_radius_px
# resolution_auto: .fruit_radius_px, .min_long_side, .max_long_side, .without_masks (defaults in
# fruitsplat.io.resolution.ResolutionOptions); auto measures the dataset's masks, or segment=files' segment.path
undistort: true      # false: refuse cameras with lens distortion
masks: true          # false: ignore semantics/ (masks come from a segmenter)
roi: null            # [xmin, ymin, zmin, xmax, ymax, zmax]; null: scene.json, sparse points or cameras
roi_camera_fraction: 0.5
# frame: data.frame.mode=auto|canonical|input, .up=auto|cameras|ground, .roi_visible_fraction, ... (defaults in
# fruitsplat.orient.FrameOptions): without an ROI the run works in a canonical frame found from the data
views:
  mode: all          # all | first | every | random
  n: null
  every: 1
  seed: 0
