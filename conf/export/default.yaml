# The exporter: a uniform grid over the ROI, kept where dense and fruit. One threshold serves every
# backend: density_mode radius asks that one fruit radius of the local density be at least half
# opaque (1 - exp(-sigma * r) >= 0.5), a scale-free reading of "solid enough to be fruit" that does
# not change with the voxel size or the scene's units.
# Every key and its default: ExportConfig (fruitsplat/export.py); this file lists only what differs.
defaults:
  - export_schema
