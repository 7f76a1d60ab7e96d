# apple: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: apple
# size_m: 0.08           # optional long diameter in metres: makes outputs metric (fruit.estimate.*: the measurement)
colour:                  # segment=color: HSV range, hue in degrees (lo > hi wraps through red)
  hue: [[340.0, 30.0]]
  saturation: [0.45, 1.0]
  value: [0.1, 1.0]
