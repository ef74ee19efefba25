pred: ???
data: ???
scenes: null
threshold_m: null      # null = 1.5 finest voxels
max_depth_m: 3.0
point_voxel_m: 0.02
trim: true
upper_bound: false
hydra:
  run:
    dir: ${pred}
  output_subdir: null
  job:
    chdir: false
