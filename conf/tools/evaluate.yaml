# python evaluate.py pred=DIR data=DATA_ROOT [protocol=atlas|atlas_fixed|occlusion_mask|all] ...
# (kept apart from conf/'s groups so that `data=` is a plain value)
pred: ???              # folder of <scene>.ply (+ <scene>.npz); with ckpt=, reconstructions are written here
data: ???              # folder of prepared scene folders (ground truth)
scenes: null           # null = every <scene>.ply in pred (with ckpt=: every scene folder in data)
protocol: atlas        # atlas | atlas_fixed | occlusion_mask | all | a list, e.g. [atlas,occlusion_mask]
threshold_m: null      # Prec / Recall threshold; null = 1.5 finest voxels (5 cm at the paper's 4 cm voxels)
max_depth_m: 3.0       # depth cut-off of every re-fusion, as the ground truth
trunc_vox: 3.0
point_voxel_m: 0.02    # downsampling cube of the points
points: dense          # dense | vertices | samples
num_samples: 200000    # points=samples
seed: 0
gt_surface: auto       # auto (GT mesh if the scene has one) | mesh | depth
frame_step: 1          # use every n-th frame of the scene for rendering / re-fusion (1 = all)
depth_metrics: true
trim: true             # false: the "atlas" protocol without trimming the prediction
upper_bound: false     # also score TSDF fusion of the true depth (= baselines=[gt_fusion])
baselines: []          # any of gt_fusion, mvs
mvs:                   # the plane-sweep baseline (atlas.baselines.mvs)
  cost: census         # census | ncc
  width: 160
  num_planes: 64
  num_sources: 4
  frame_step: 3        # every 3rd frame is a reference view
pictures: true         # per-scene PNGs and report.md
method: atlas          # the name of the evaluated prediction in the tables
ckpt: null             # reconstruct every scene with this checkpoint first (into pred, or the job folder of a multirun)
reconstruct:
  num_frames: null     # null or all = every frame; N = N evenly spaced frames
  precision: auto      # bf16 where this machine runs it natively, else fp32 (atlas.runtime.precision)
  chunk_frames: 16
  mesh_min_views: 1    # mesh only cells whose voxels at least this many frames saw (0: every cell)
  mesh_near_prior_vox: 1  # with a TSDF prior (accumulator=ray_cue): mesh only cells within this many voxels of one a ray's depth reached (null: all)
  mesh_prior_min_frames: 2  # ...of one at least this many frames' ray depths reached (1: any; docs/results.md)
  mask_colourless: true   # with accumulator=ray_cue: leave out the pixels dark in every frame (undistortion borders)
torch_threads: auto     # auto: the cores not kept busy by other processes (re-measured while training) | N
omp_wait_policy: auto    # auto: OpenMP's default (spin briefly, then sleep) | passive: sleep at once | active: spin (OMP_WAIT_POLICY wins)
defaults:
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: ${pred}
  sweep:
    dir: ${pred}/sweep
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [pred, data, scenes, ckpt, torch_threads, omp_wait_policy, baselines, pictures, upper_bound]
  callbacks:
    ablation:
      _target_: atlas.evaluation.ablation.AblationCallback
      key: num_frames
  output_subdir: null
