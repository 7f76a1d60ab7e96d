# pear: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: pear
shape: pear
# size_m: 0.08           # optional long diameter in metres: makes outputs metric (fruit.estimate.*: the measurement)
axes: [0.62, 0.62, 1.0]
prompt: pear            # open-vocabulary segmenters: a singular noun
colour:                  # segment=color: HSV range, hue in degrees (lo > hi wraps through red)
  hue: [[50.0, 88.0]]
  saturation: [0.5, 1.0]
  value: [0.12, 1.0]
