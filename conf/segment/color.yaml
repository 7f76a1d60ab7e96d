# HSV range of the fruit preset (fruit.colour), then morphology; no training. Sizes are fractions of
# the image's shorter side (0.004 of 256 px = 1 px; of 3000 px = 12 px). The ranges per fruit were
# set from the fruit and background HSV statistics of synthetic seed 1 (experiments/bench_segment.py
# measures other seeds).
# Every key and its default: ColorSegmentConfig (fruitsplat/segment/config.py); this file lists only what differs.
defaults:
  - color_schema

name: color
