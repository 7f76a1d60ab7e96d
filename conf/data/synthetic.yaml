# The embedded default: a procedural fruit tree of the selected `scene` preset, rendered with the
# `cameras` and `render` settings, generated into a cache keyed by that config (or reused).
defaults:
  - synthetic_schema

kind: synthetic
cache_dir: ${oc.env:FRUITSPLAT_CACHE,'~/.cache/fruitsplat'}/synthetic
downscale: 1
masks: true
roi: null
views:
  mode: all
  n: null
  every: 1
  seed: 0
