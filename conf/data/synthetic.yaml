# The embedded default: a procedural fruit tree of the selected `scene` preset, rendered with the
# `cameras` and `render` settings, generated into a cache keyed by that config (or reused).
# Every key and its default: SyntheticDataConfig and LoadOptions (fruitsplat/io/config.py, fruitsplat/io/nerfstudio.py); this file lists only what differs.
defaults:
  - synthetic_schema

kind: synthetic
cache_dir: ${cache_dir}/synthetic
views:
  seed: ${seed}
