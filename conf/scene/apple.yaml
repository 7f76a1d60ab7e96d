# apple tree (paper GT 283); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: apple
  shape: sphere
  radius: 0.04
  radius_spread: 0.1
  axes: [1.0, 1.0, 1.0]
  count: 283
  cluster_fraction: 0.3
  max_cluster: 4
  colour_hsv: [0.005, 0.8, 0.72]
  colour_spread: [0.02, 0.08, 0.1]
tree:
  trunk_height: 0.9
  crown_radii: [1.3, 1.3, 1.0]
  crown_centre_height: 1.9
leaves:
  count: 14000
  size: 0.07
