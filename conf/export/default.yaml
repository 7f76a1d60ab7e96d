# The exporter: a uniform grid over the ROI, kept where dense and fruit. One threshold serves every
# backend: density_mode radius asks that one fruit radius of the local density be at least half
# opaque (1 - exp(-sigma * r) >= 0.5), a scale-free reading of "solid enough to be fruit" that does
# not change with the voxel size or the scene's units.
defaults:
  - export_schema

voxel_size: 0.0            # world units; 0: fruit radius / voxels_per_radius
voxels_per_radius: 8.0
density_mode: radius       # radius: 1 - exp(-sigma * r) | alpha: 1 - exp(-sigma * voxel) | raw: sigma
density_threshold: 0.5
fruit_threshold: 0.9
chunk_points: 262144       # grid points per field query: bounds peak memory
brick_voxels: 16           # walk the grid in bricks this many voxels a side, skipping those no fruit can reach (0: all)
diagnostic_points: 200000  # random grid points whose density distribution the stats report
max_grid_points: 1000000000
progress: true
