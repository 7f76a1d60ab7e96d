# Splatting small enough to fit in seconds: checks an install or a pipeline change end to end, not quality.
defaults:
  - splat

name: splat
preset: splat_tiny
steps: 150
init:
  n_box: 1000
  n_background: 300
densify:
  start: 50
  every: 50
  max_gaussians: 4000
schedule:
  - {from_fraction: 0.0, downscale: 1, crop: 0}
eval_every: 0
checkpoint_every: 50
