# Photo-like captures for the SfM path: JPEGs of render.photo.width x height (2048 x 1536, replacing
# cameras.resolution), exposure / white-balance jitter, motion blur, radial distortion, EXIF focal and
# orientation (some shots stored rotated). Writes images/ and semantics/ only; the truth goes to
# fruits.json, cameras_true.json and scene_true.json, which no loader reads. Other keys: fruitsplat.synth.photo.PhotoParams.
defaults:
  - default

supersample: 1           # photos are blurred and compressed anyway; 4x the rays would buy nothing
sparse_points: 0         # SfM finds its own points
photo:
  enabled: true
