# Semantic NeRF, CPU default (README, "Backends"): dense grids + occupancy skipping. Every value is
# NerfConfig's default (fruitsplat/backends/nerf/config.py, the one source of truth); presets list what differs.
defaults:
  - nerf_schema

name: nerf
preset: nerf
seed: ${seed}
