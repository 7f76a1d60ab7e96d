# Semantic NeRF with more capacity, for GPUs: finer grids, more rays and samples per step.
defaults:
  - nerf

name: nerf
preset: nerf_big
density_res: 256
color_res: 192
view_dependent: true
fruit_res: 128
samples_per_ray: 256
rays_per_step: 8192
steps: 6000
occupancy_res: 128
