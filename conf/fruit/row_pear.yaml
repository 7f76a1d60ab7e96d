# The pear counting template, for the row_pear scene.
defaults:
  - pear
