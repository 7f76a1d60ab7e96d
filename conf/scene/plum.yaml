# plum tree (paper GT 781); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: plum
  shape: ellipsoid
  radius: 0.02
  radius_spread: 0.1
  axes: [0.9, 0.9, 1.0]
  count: 781
  cluster_fraction: 0.4
  max_cluster: 5
  colour_hsv: [0.8, 0.6, 0.4]
  colour_spread: [0.02, 0.08, 0.08]
tree:
  trunk_height: 0.9
  crown_radii: [1.2, 1.2, 1.0]
  crown_centre_height: 1.9
leaves:
  count: 14000
  size: 0.06
