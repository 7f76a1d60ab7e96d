# The peach counting template, for the row_peach scene.
defaults:
  - peach
