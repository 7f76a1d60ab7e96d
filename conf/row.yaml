# Root config of `fruitsplat-row`: count a row of trees, one job per tree. The same groups and keys as
# `fruitsplat` (conf/config.yaml); the default data is a synthetic apple hedgerow walked on both sides. Photos:
#   fruitsplat-row data=colmap data.path=DIR [fruit=apple] [hydra/launcher=joblib]
defaults:
  - config
  - override scene: row_apple
  - override cameras: row_walk
  - _self_

hydra:
  run:
    dir: outputs/row/${now:%Y-%m-%d_%H-%M-%S}
