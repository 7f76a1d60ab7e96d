# Export thresholds for the NeRF backend. density_threshold is the alpha of one voxel step:
# with voxels of r/8, 0.083 = 1 - 0.5^(1/8) means "one fruit radius of this density is half opaque",
# a scale-free reading of "solid enough to be fruit".
defaults:
  - default

density_mode: alpha
density_threshold: 0.083
fruit_threshold: 0.9
