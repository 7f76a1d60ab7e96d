# @package _global_
# NeRF vs splatting on the default apple scene:  fruitsplat +experiment=backends
# then: fruitsplat-collect multirun/<date>/<time>
# (the splatting backend lands with issue 6; until then this sweeps the NeRF presets)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      backend: nerf
