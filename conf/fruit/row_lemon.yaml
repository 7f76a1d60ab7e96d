# The lemon counting template, for the row_lemon scene.
defaults:
  - lemon
