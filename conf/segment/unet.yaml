# A small U-Net. Without `weights` it trains first (cached by its config under the fit cache) on
# synthetic views of other seeds of the scene preset, or on a folder of annotated photos
# (train.source=folder train.path=DIR with images/ and semantics/). ~3 min on 2 CPU cores.
defaults:
  - unet_schema

name: unet
cache: true
weights: null
base_channels: 16
depth: 3
tile: 256
overlap: 32
threshold: 0.5
binary: false
train:
  source: synthetic
  path: null
  seeds: [101]
  n_views: 24
  steps: 400
  batch: 8
  crop: 96
  lr: 2.0e-3
  weight_decay: 1.0e-4
  positive_weight: 0.0
  seed: 0
