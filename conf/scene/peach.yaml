# peach tree (paper GT 152); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: peach
  shape: sphere
  radius: 0.037
  radius_spread: 0.1
  axes: [1.0, 1.0, 1.0]
  count: 152
  cluster_fraction: 0.25
  max_cluster: 3
  colour_hsv: [0.05, 0.7, 0.82]
  colour_spread: [0.015, 0.08, 0.08]
tree:
  trunk_height: 0.8
  crown_radii: [1.2, 1.2, 0.9]
  crown_centre_height: 1.7
leaves:
  count: 11000
  size: 0.09
