# Rings of views at several heights around the tree (the paper's real capture).
defaults:
  - hemisphere

placement: rings
rings: 3
min_elevation_deg: 5.0
max_elevation_deg: 40.0
