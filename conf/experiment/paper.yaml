# @package _global_
# The paper's recipe (SPEC §7): ResNet50-FPN, 50 frames, 160x160x64 at 4 cm, Adam 5e-4,
# 16-bit mixed precision, DDP over all GPUs with synced batchnorm, one scene per GPU.
defaults:
  - override /backbone: resnet50_fpn
  - override /trainer: ddp

voxel_size_m: 0.04
grid_dims: [160, 160, 64]
num_frames: 50
image_size: [640, 480]
optim:
  lr: 5.0e-4
data:
  batch_size: 1
  num_workers: 4
