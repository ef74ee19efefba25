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
  - logger: [csv]
  - optim: adam
  - experiment: synthetic_cpu

seed: 0
# finest voxel size in metres; the default experiment overrides it (experiment/synthetic_cpu.yaml: 0.08,
# experiment/paper.yaml: 0.04), so the composed value is the experiment's. Nothing else sets it: model and
# dataset build their grids from it (a pyramid: this size x the decoder's integer scales), and the GT, the
# heads' keys and the meshes take the scale from those grids.
voxel_size_m: 0.04
# training sample grid at the finest scale (divisible by 8)
grid_dims: [160, 160, 64]
num_frames: 50
image_size: [640, 480]   # width, height the images are resized to

out_dir: ${hydra:runtime.output_dir}
resume: null             # path of a checkpoint to resume from
torch_threads: auto     # auto: the cores not kept busy by other processes (re-measured while training) | N
omp_wait_policy: auto    # auto: OpenMP's default (spin briefly, then sleep) | passive: sleep at once | active: spin (OMP_WAIT_POLICY wins)
checkpoint_every_n_steps: 200
keep_checkpoints: false  # true: also keep checkpoints/step_XXXXXX.ckpt at every checkpoint step
# a NaN / inf loss skips the step; this many in a row stop the run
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
