# Random views on the upper hemisphere around the crown (the paper's synthetic data).
# Every key and its default: CameraParams (fruitsplat/synth/config.py); this file lists only what differs.
defaults:
  - cameras_schema
