# Root config of `fruitsplat`. The default data is the synthetic apple tree; real data:
# data=folder data.path=DIR (FruitNeRF/nerfstudio layout) or data=colmap data.path=DIR.
defaults:
  - fruitsplat_schema
  - data: synthetic
  - scene: apple
  - cameras: hemisphere
  - render: default
  - fruit: ${scene}
  - count: default
  - export: default
  - backend: nerf
  - _self_

device: auto
threads: 0
seed: 0
