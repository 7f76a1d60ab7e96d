# A walk past a row: down one side, a turn around its end, back up the other, frames at a stride as a video gives
# them; a phone's wide lens in landscape. Every key and its default: CameraParams (fruitsplat/synth/config.py).
defaults:
  - cameras_schema

placement: row_walk
stride: 0.2  # metres walked between frames: 167 frames for the 6-tree row, more for a longer one
resolution: 320
aspect: 1.3333
focal_mm: 24.0
