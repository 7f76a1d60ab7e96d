# HSV range of the fruit preset (fruit.colour), then morphology; no training. Sizes are fractions of
# the image's shorter side (0.004 of 256 px = 1 px; of 3000 px = 12 px). The ranges per fruit were
# set from the fruit and background HSV statistics of synthetic seed 1 (experiments/bench_segment.py
# measures other seeds).
defaults:
  - color_schema

name: color
cache: true
blur_fraction: 0.0         # off: fruit a few pixels wide (a 256² view of a whole tree) vanish under any blur
open_fraction: 0.0         # off for the same reason; raise for close-up photos
close_fraction: 0.0
min_area_fraction: 2.0e-5  # drops single-pixel specks (1.3 px of a 256² image)
fill_holes: true
