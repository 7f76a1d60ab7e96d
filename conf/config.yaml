# Root config. Select a dataset with data=folder|colmap and data.path=...
defaults:
  - fruitsplat_schema
  - data: folder
  - _self_

device: auto
threads: 0
seed: 0
