# The plum counting template, for the row_plum scene.
defaults:
  - plum
