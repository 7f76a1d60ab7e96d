# mango: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: mango
shape: ellipsoid
# size_m: 0.08           # optional long diameter in metres: makes outputs metric (fruit.estimate.*: the measurement)
axes: [0.7, 0.6, 1.0]
prompt: mango            # open-vocabulary segmenters: a singular noun
colour:                  # segment=color: HSV range, hue in degrees (lo > hi wraps through red)
  hue: [[20.0, 80.0]]
  saturation: [0.55, 1.0]
  value: [0.1, 1.0]
