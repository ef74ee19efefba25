# python evaluate.py pred=DIR data=DATA_ROOT (kept apart from conf/'s groups so that `data=` is a plain value)
pred: ???
data: ???
scenes: null
threshold_m: null      # null = 1.5 finest voxels
max_depth_m: 3.0
point_voxel_m: 0.02
trim: true
upper_bound: false
defaults:
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: ${pred}
  output_subdir: null
  job:
    chdir: false
