# The cascaded counter. Lengths are multiples of the fruit radius r (…_radii) or of the export
# voxel size v (…_voxels); set the absolute twin (outlier_radius, dbscan_eps, merge_distance) to pin one.
defaults:
  - count_schema

max_voxels_per_radius: 8.0   # finer clouds are voxel-downsampled to r / this first
outlier_radius_voxels: 2.0
outlier_radius: 0.0
outlier_fill: 0.25
outlier_min_neighbours: 0
dbscan_eps_voxels: 1.8
dbscan_eps: 0.0
dbscan_min_samples: 4
merge_radii: 1.0
merge_distance: 0.0
merge_max_extent_radii: 2.6
volume: voxels
volume_voxel_radii: 0.34
multi_volume_ratio: 1.11
multi_extent_radii: 2.7
prune_volume_ratio: 0.12
min_points: 8
max_k: 6
min_separation_radii: 1.5
hausdorff_percentile: 95.0
tie_voxels: 0.5
estimate_min_points: 30
