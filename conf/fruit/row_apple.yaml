# The apple counting template, for the row_apple scene.
defaults:
  - apple
