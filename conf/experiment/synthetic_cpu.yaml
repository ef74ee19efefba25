# @package _global_
# The CPU recipe (make demo): small enough to learn on 2 cores in about 9 minutes (8 cm voxels, 64x64x32
# grid, 20 frames of 160x120, precision auto: bf16 where native, else fp32). Beyond the paper, measured in
# docs/results.md: the 2D features are normalised grey patches of each image at full resolution (backbone=ncc: no
# weights, blind to each frame's gain and offset; their variance over the frames is the NCC cost of plane-sweep
# stereo); the accumulator (accumulator=ray_cue) fuses each ray's depth of least variance into a TSDF, and the 3D CNN reads that TSDF and its confidence only (not
# the averaged features: with colour features they cost F 0.10 on real captures), as does the TSDF head (use_prior=auto).
# Frames are drawn from the whole sequence, as in the paper.
defaults:
  - override /trainer: cpu
  - override /backbone: ncc
  - override /accumulator: ray_cue

voxel_size_m: 0.08
grid_dims: [64, 64, 32]
num_frames: 20
image_size: [160, 120]
decoder:
  channels: [16, 32, 64, 128]
  encoder_blocks: [1, 1, 1, 1]
  decoder_blocks: [1, 1, 1]
  channels_last: true  # faster in fp32 and bf16 (benchmarks/precision.py); within the recipe's own rounding drift (docs/performance.md)
heads:
  tsdf:
    band_weight: 4.0  # the surface band (|tsdf| < 1) weighs 4x in the loss (measured in docs/results.md)
optim:
  lr: 1.0e-3
trainer:
  max_steps: 1200
