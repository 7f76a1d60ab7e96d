# Masks from files: path null reads the dataset's own semantics/ (for the synthetic scene: its exact
# masks); any folder with <image stem>.png|jpg, e.g. a cached semantics_<segmenter>_<key>/.
# Every key and its default: FilesSegmentConfig (fruitsplat/segment/config.py); this file lists only what differs.
defaults:
  - files_schema

name: files
