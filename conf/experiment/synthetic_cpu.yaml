# @package _global_
# The CPU recipe: small enough to learn on 2 cores (8 cm voxels, 64x64x32 grid, 160x120 images, bf16).
defaults:
  - override /trainer: cpu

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
