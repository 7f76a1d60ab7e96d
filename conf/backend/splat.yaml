# Semantic Gaussian splatting, CPU default (README, "Backends"): every knob of SplatConfig.
# Coarse-to-fine: 1/4 resolution, then 1/2, then full resolution on random crops (a constant step cost).
defaults:
  - splat_schema

name: splat
steps: 1500
sh_degree: 0
sh_every: 1000
init:
  n_box: 6000
  box_scale: 1.5
  box_below: 0.5
  n_background: 3000
  background_radius: 3.0
  opacity: 0.1
  scale_neighbours: 3
  colour_views: 8
lr:
  means: 1.6e-4
  means_final: 0.01
  scales: 5.0e-3
  quats: 1.0e-3
  opacities: 5.0e-2
  sh0: 2.5e-3
  sh_rest: 1.25e-4
  fruit: 5.0e-2
densify:
  start: 200
  stop_fraction: 0.7
  every: 100
  grad_threshold: 2.0e-4
  small_scale: 0.01
  prune_opacity: 0.005
  prune_scale: 0.1
  reset_every: 1500
  reset_opacity: 0.01
  max_gaussians: 30000
raster:
  block: 4
  low_pass: 0.3
  near: 0.01
  alpha_min: 0.00392156862745098   # 1/255
  alpha_max: 0.99
  t_min: 1.0e-4
  fov_clamp: 1.3
  depth_stage: 32
schedule:
  - {from_fraction: 0.0, downscale: 4, crop: 0}
  - {from_fraction: 0.3, downscale: 2, crop: 0}
  - {from_fraction: 0.6, downscale: 1, crop: 128}
ssim_weight: 0.2
ssim_window: 11
fruit_weight: 0.5
background: [0.0, 0.0, 0.0]
eval_every: 1000
eval_views: 2
checkpoint_every: 1000
query_cutoff: 3.0
query_chunk: 4000000
# the grids that find a point's Gaussians; measured on a trained apple model, 400k export points:
# (0.5, 64, 4) tested 39 pairs per point for 2.6 inside, (0.25, 512, 3) queries 2-2.7x faster
query_cell_scale: 0.25
query_max_cells: 512
query_level_factor: 3
threads: 0
seed: 0
