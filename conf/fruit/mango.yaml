# mango: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: mango
shape: ellipsoid
radius: null
axes: [0.7, 0.6, 1.0]
size_spread: 0.2
template_ply: null
fill: surface
