# The synthetic scene's exact masks (data=synthetic only).
defaults:
  - gt_schema

name: gt
