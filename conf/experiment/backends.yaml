# @package _global_
# NeRF vs splatting vs the oracle (their ceiling) on the default apple scene:  fruitsplat +experiment=backends
# then: fruitsplat-collect multirun/<date>/<time>
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      backend: nerf,splat,oracle  # oracle: the ceiling of any field trained on these views
