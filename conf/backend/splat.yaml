# Semantic Gaussian splatting, CPU default (README, "Backends"): coarse to fine, 1/4 resolution, then 1/2,
# then full resolution on random crops (a constant step cost). Every value is SplatConfig's default
# (fruitsplat/backends/splat/config.py, the one source of truth); presets list what differs.
defaults:
  - splat_schema

name: splat
preset: splat
seed: ${seed}
