# A small U-Net. Without `weights` it trains first (cached by its config under the fit cache) on
# synthetic views of other seeds of the scene preset, or on a folder of annotated photos
# (train.source=folder train.path=DIR with images/ and semantics/). ~3 min on 2 CPU cores.
# Every key and its default: UnetSegmentConfig and UnetTrainConfig (fruitsplat/segment/config.py); this file lists only what differs.
defaults:
  - unet_schema

name: unet
train:
  seed: ${seed}
