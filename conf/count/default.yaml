# The cascaded counter. Lengths are multiples of the fruit radius r (…_radii) or of the export voxel size v
# (…_voxels). Every key and its default: CountConfig (fruitsplat/count/config.py); this file lists only what differs.
defaults:
  - count_schema
