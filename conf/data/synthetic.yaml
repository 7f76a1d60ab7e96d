# The embedded default: a procedural fruit tree of the selected `scene` preset, rendered with the
# `cameras` and `render` settings, generated into a cache keyed by that config (or reused).
defaults:
  - synthetic_schema

kind: synthetic
cache_dir: ${oc.env:FRUITSPLAT_CACHE,'~/.cache/fruitsplat'}/synthetic
downscale: 1
resolution: null     # long side of the working images in pixels | auto: a fruit spans resolution_auto.fruit_radius_px
# resolution_auto: .fruit_radius_px, .min_long_side, .max_long_side, .without_masks (defaults in
# fruitsplat.io.resolution.ResolutionOptions); auto measures the dataset's masks, or segment=files' segment.path
masks: true
roi: null
views:
  mode: all
  n: null
  every: 1
  seed: 0
