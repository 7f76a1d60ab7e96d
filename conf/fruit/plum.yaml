# plum: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: plum
shape: ellipsoid
# size_m: 0.08           # optional long diameter in metres: makes outputs metric (fruit.estimate.*: the measurement)
axes: [0.9, 0.9, 1.0]
prompt: plum            # open-vocabulary segmenters: a singular noun
colour:                  # segment=color: HSV range, hue in degrees (lo > hi wraps through red)
  hue: [[260.0, 345.0]]
  saturation: [0.2, 1.0]
  value: [0.05, 0.6]
