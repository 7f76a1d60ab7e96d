# @package _global_
# NeRF vs splatting on the default apple scene:  fruitsplat +experiment=backends
# then: fruitsplat-collect multirun/<date>/<time>
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      backend: nerf,splat
