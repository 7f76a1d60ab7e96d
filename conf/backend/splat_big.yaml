# Semantic Gaussian splatting with more capacity, for GPUs: more Gaussians and steps, view-dependent
# colour (SH degree 3), full-resolution training after a short coarse start.
defaults:
  - splat

name: splat
preset: splat_big
steps: 15000
sh_degree: 3
densify:
  start: 500
  every: 100
  reset_every: 3000
  max_gaussians: 300000  # at 256² views; larger ones raise it with their side (densify.cap_side): 600,000 at 512²
schedule:
  - {from_fraction: 0.0, downscale: 2, crop: 0}
  - {from_fraction: 0.1, downscale: 1, crop: 0}
eval_every: 2500
checkpoint_every: 2500
