# Photos with a COLMAP model (sparse/0 or sparse/, binary or text), or unposed photos in images/ (SfM runs).
# Every key and its default: ColmapDataConfig, LoadOptions and SfMOptions (fruitsplat/io/config.py, nerfstudio.py, sfm.py); this file lists only what differs.
defaults:
  - colmap_schema

kind: colmap
views:
  seed: ${seed}
sfm:
  seed: ${seed}
resolution: auto     # photos: the long side at which a fruit spans resolution_auto.fruit_radius_px (or a number, or null)
# resolution_auto: .fruit_radius_px, .min_long_side, .max_long_side, .without_masks (defaults in
# fruitsplat.io.resolution.ResolutionOptions); auto measures the dataset's masks, or segment=files' segment.path
