# The mango counting template, for the row_mango scene.
defaults:
  - mango
