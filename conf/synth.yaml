# Root config of `fruitsplat-synth`: generate one synthetic dataset, e.g.
#   fruitsplat-synth scene=lemon scene.seed=3 cameras.n_views=100 cameras.resolution=256 out=data/lemon
defaults:
  - synth_schema
  - scene: apple
  - cameras: hemisphere
  - render: default
  - override hydra/job_logging: stdout
  - _self_

out: ???
overwrite: false
lock_wait_s: 10800  # seconds to wait for another job making the same dataset (0: forever)

# A generator writes only its dataset: no Hydra run folder, no log file.
hydra:
  run:
    dir: .
  output_subdir: null
