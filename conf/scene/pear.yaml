# pear tree (paper GT 250); lengths in metres, colours HSV with hue in [0, 1).
# Unset fields take the defaults of fruitsplat.synth.config.SceneParams.
defaults:
  - scene_schema

fruit:
  name: pear
  shape: pear
  radius: 0.05
  radius_spread: 0.1
  axes: [0.62, 0.62, 1.0]
  count: 250
  cluster_fraction: 0.25
  max_cluster: 3
  colour_hsv: [0.19, 0.7, 0.72]
  colour_spread: [0.02, 0.08, 0.08]
tree:
  trunk_height: 1.0
  crown_radii: [1.2, 1.2, 1.3]
  crown_centre_height: 2.2
leaves:
  count: 13000
  size: 0.07
