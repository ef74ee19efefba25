# Training config. `python train.py --cfg job` prints the composed result.
# The default recipe is `experiment=synthetic_cpu` on the built-in synthetic scenes.
defaults:
  - _self_
  - backbone: light_fpn
  - accumulator: mean
  - decoder: encoder_decoder
  - heads: [tsdf]
  - data: synthetic
  - trainer: cpu
  - logger: [csv]          # each logger/<name>.yaml is instantiated from its _target_ (logger=[csv,wandb], logger=[])
  - callbacks: [checkpoint, nonfinite]   # each callbacks/<name>.yaml is instantiated from its _target_
  - optim: adam             # the model's optimiser (_target_, _partial_): optim=adamw, optim.lr=...
  - experiment: synthetic_cpu

seed: 0
# The sample geometry is set in one place, the experiment (experiment/synthetic_cpu.yaml: 8 cm, 64x64x32,
# 20 frames of 160x120; experiment/paper.yaml: 4 cm, 160x160x64, 50 frames of 640x480); composing without
# one is an error naming the missing key. Model and dataset build their grids from voxel_size_m (a pyramid:
# this size x the decoder's integer scales), and the GT, the heads' keys and the meshes take the scale from
# those grids.
voxel_size_m: ???   # finest voxel size in metres
grid_dims: ???      # training sample grid at the finest scale (divisible by 8)
num_frames: ???     # frames per training sample
image_size: ???     # width, height the images are resized to

out_dir: ${hydra:runtime.output_dir}
resume: null             # path of a checkpoint to resume from
init_weights: null       # fine-tuning: a checkpoint (or weights/*.ckpt) whose weights the model starts from, with a fresh optimiser and schedule; its network must be the one this config describes
torch_threads: auto     # auto: the cores not kept busy by other processes (re-measured while training) | N
threads_interval_s: 10.0  # torch_threads=auto: seconds of training between two re-measurements
omp_wait_policy: auto    # auto: OpenMP's default (spin briefly, then sleep) | passive: sleep at once | active: spin (OMP_WAIT_POLICY wins)
malloc_keep: true       # keep freed memory in the heap for the next step (glibc): fewer page faults, the same numerics
checkpoint_every_n_steps: 200   # last.ckpt every this many optimizer steps (callbacks/checkpoint.yaml)
keep_checkpoints: false  # true: also keep checkpoints/step_XXXXXX.ckpt at every checkpoint step
# a NaN / inf loss skips the step; this many in a row stop the run (callbacks/nonfinite.yaml)
max_nonfinite_steps: 10
paths:
  data_dir: ${oc.env:ATLAS_DATA_DIR,data}

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
