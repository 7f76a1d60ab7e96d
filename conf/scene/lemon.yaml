# lemon tree (paper GT 326); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: lemon
  shape: ellipsoid
  radius: 0.045
  radius_spread: 0.1
  axes: [0.75, 0.75, 1.0]
  count: 326
  cluster_fraction: 0.3
  max_cluster: 4
  colour_hsv: [0.15, 0.85, 0.85]
  colour_spread: [0.01, 0.06, 0.06]
tree:
  trunk_height: 0.7
  crown_radii: [1.4, 1.4, 1.2]
  crown_centre_height: 1.9
leaves:
  count: 16000
  size: 0.08
  colour_hsv: [0.3, 0.7, 0.35]
