# A dataset in the FruitNeRF / nerfstudio layout: transforms.json, images/, semantics/ (optional).
# Every key and its default: DataConfig and LoadOptions (fruitsplat/io/config.py, fruitsplat/io/nerfstudio.py); this file lists only what differs.
defaults:
  - folder_schema

kind: folder
views:
  seed: ${seed}
