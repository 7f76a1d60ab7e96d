# @package _global_
# The paper's views x resolution figure:  fruitsplat +experiment=views_resolution
# 21 runs with the default (splatting) backend; add backend=nerf,splat for both; on 2 CPU cores the 512 px column is impractical (hours per run): restrict it with e.g.
#   fruitsplat +experiment=views_resolution 'cameras.resolution=128,256'
# Held-out views are every 10th view, so the 5-view runs train on all five (holdout needs >= 20 views).
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cameras.n_views: 5,10,20,30,40,60,100
      cameras.resolution: 128,256,512
      backend: splat
