# mango tree (paper GT 1150); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: mango
  shape: ellipsoid
  radius: 0.055
  radius_spread: 0.1
  axes: [0.7, 0.6, 1.0]
  count: 1150
  cluster_fraction: 0.35
  max_cluster: 4
  colour_hsv: [0.13, 0.75, 0.75]
  colour_spread: [0.04, 0.1, 0.1]
tree:
  trunk_height: 1.1
  trunk_radius: 0.12
  crown_radii: [2.2, 2.2, 1.7]
  crown_centre_height: 2.9
  branches: 9
  branch_radius: 0.06
leaves:
  count: 18000
  size: 0.16
  colour_hsv: [0.3, 0.7, 0.32]
