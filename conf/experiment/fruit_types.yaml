# @package _global_
# The paper's Table I: six fruit presets, ground-truth masks, every backend:  fruitsplat +experiment=fruit_types
# `fruit: ${scene}` in config.yaml makes the counter follow the scene preset.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      scene: apple,pear,plum,lemon,peach,mango
      backend: nerf,splat
