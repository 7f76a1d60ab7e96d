# A NeRF small enough to fit in seconds: checks an install or a pipeline change end to end, not quality.
defaults:
  - nerf

name: nerf
preset: nerf_tiny
steps: 150
density_res: 48
color_res: 32
fruit_res: 24
outer_res: 16
samples_per_ray: 48
rays_per_step: 1024
ray_passes: 0  # as configured at any view size: a check, not a fit
occupancy_warmup: 60
occupancy_every: 20
eval_every: 0
checkpoint_every: 50
