# python reconstruct.py ckpt=PATH scene=SCENE_DIR out=DIR [num_frames=N]
ckpt: ???
scene: ???
out: ???
num_frames: null        # null = every frame; N = N evenly spaced frames
image_size: null        # null = the size the model was trained with
chunk_frames: 16
fit_depth_m: 3.0        # the grid covers the cameras' frustums up to this depth...
max_extent_m: [16.0, 16.0, 4.16]   # ...capped at this extent (SPEC test grid 400x400x104 at 4 cm)
device: cpu
precision: auto         # auto (bf16 where this machine runs it natively, else fp32) | bf16 | 16 | 32 (atlas.runtime.precision)
torch_threads: auto     # auto: the cores not kept busy by other processes (re-measured while training) | N
omp_wait_policy: auto    # auto: OpenMP's default (spin briefly, then sleep) | passive: sleep at once | active: spin (OMP_WAIT_POLICY wins)
mesh_min_views: 1       # mesh only cells whose voxels at least this many frames saw (0: all cells)
mesh_near_prior_vox: 1  # with a TSDF prior (accumulator=ray_cue): mesh only cells within this many voxels of one a ray's depth reached (null: all)
mesh_prior_min_frames: 2  # ...of one at least this many frames' ray depths reached (1: any; docs/results.md)
mask_colourless: true   # with accumulator=ray_cue: leave out the pixels dark in every frame (undistortion borders)
check: true            # run the pose-convention checker first and refuse a scene with errors
defaults:
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: ${out}
  output_subdir: null
  job:
    chdir: false
