# The exporter: a uniform grid over the ROI, kept where dense and fruit. Backends bring their own
# thresholds (export/nerf.yaml, export/splat.yaml) since their density units differ.
defaults:
  - export_schema

voxel_size: 0.0            # world units; 0: fruit radius / voxels_per_radius
voxels_per_radius: 8.0
density_mode: alpha        # alpha: 1 - exp(-sigma * voxel) (scale-free) | raw: sigma
density_threshold: 0.5
fruit_threshold: 0.9
chunk_points: 262144       # grid points per field query: bounds peak memory
max_grid_points: 1000000000
progress: true
