# Semantic NeRF, CPU default (DESIGN §7): dense grids + occupancy skipping; every knob of NerfConfig.
defaults:
  - nerf_schema

name: nerf
box_scale: 1.5
box_below: 0.5
density_res: 128
color_res: 96
color_channels: 12
fruit_res: 64
fruit_channels: 4
hidden: 64
fruit_hidden: 32
init_alpha: 0.01
samples_per_ray: 128
rays_per_step: 2048
steps: 3000
lr_grid: 0.1
lr_mlp: 0.001
lr_decay: 0.1
occupancy_res: 64
occupancy_every: 50
occupancy_warmup: 500
occupancy_threshold: 0.5
weight_threshold: 0.0001
fruit_weight: 1.0
distortion_weight: 0.001
tv_weight: 1e-05
tv_every: 4
background_logit: -8.0
eval_every: 500
eval_views: 2
chunk_rays: 4096
chunk_points: 262144
threads: 0
seed: 0
