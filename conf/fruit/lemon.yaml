# lemon: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: lemon
shape: ellipsoid
# size_m: 0.08           # optional long diameter in metres: makes outputs metric (fruit.estimate.*: the measurement)
axes: [0.75, 0.75, 1.0]
prompt: lemon            # open-vocabulary segmenters: a singular noun
colour:                  # segment=color: HSV range, hue in degrees (lo > hi wraps through red)
  hue: [[45.0, 72.0]]
  saturation: [0.62, 1.0]
  value: [0.12, 1.0]
