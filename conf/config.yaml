# Root config of `fruitsplat`. The default data is the synthetic apple tree; real data:
# data=folder data.path=DIR (FruitNeRF/nerfstudio layout) or data=colmap data.path=DIR.
defaults:
  - fruitsplat_schema
  - data: synthetic
  - scene: apple
  - cameras: hemisphere
  - render: default
  - fruit: ${scene}
  - count: default
  - export: default
  - backend: splat
  - segment: files
  - _self_

device: auto
threads: 0
seed: 0
holdout_every: 10
reuse: true
cache_dir: ${oc.env:FRUITSPLAT_CACHE,'~/.cache/fruitsplat'}  # the root of every cache (fits/, synthetic/, segmenters/)
fit_cache_dir: ${cache_dir}/fits  # '' : no fit cache
record: true
record_images: 4
stop_after: null
lock_wait_s: 10800  # seconds a job waits for another job's lock on the same cache entry (0: forever)
