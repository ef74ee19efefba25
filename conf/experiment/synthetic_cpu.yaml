# @package _global_
# The CPU recipe (make demo): small enough to learn on 2 cores in about 8 minutes (8 cm voxels, 64x64x32
# grid, 20 frames of 160x120, bf16). Beyond the paper, measured in docs/results.md: the 2D features are the
# normalised image at full resolution (backbone=colour) and the accumulator (accumulator=mean_variance) adds the per-voxel variance
# over the frames. Frames are drawn from the whole sequence, as in the paper (frame_selection=crop, drawing
# them by how much of the crop they see, measured no better over 3 seeds).
defaults:
  - override /trainer: cpu
  - override /backbone: colour
  - override /accumulator: mean_variance

voxel_size_m: 0.08
grid_dims: [64, 64, 32]
num_frames: 20
image_size: [160, 120]
decoder:
  channels: [16, 32, 64, 128]
  encoder_blocks: [1, 1, 1, 1]
  decoder_blocks: [1, 1, 1]
optim:
  lr: 1.0e-3
trainer:
  max_steps: 1200
