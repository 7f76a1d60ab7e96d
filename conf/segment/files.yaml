# Masks from files: path null reads the dataset's own semantics/ (for the synthetic scene: its exact
# masks); any folder with <image stem>.png|jpg, e.g. a cached semantics_<segmenter>_<key>/.
defaults:
  - files_schema

name: files
path: null
