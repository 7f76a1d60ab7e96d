# peach: shape and proportions of the counting template. radius null: taken from the
# dataset (synthetic scenes store it) or estimated from the fruit cloud (real data has arbitrary scale).
defaults:
  - fruit_schema

name: peach
shape: sphere
radius: null
axes: [1.0, 1.0, 1.0]
size_spread: 0.2
template_ply: null
fill: surface
