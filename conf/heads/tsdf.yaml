# @package heads.tsdf
# TSDF at every decoded scale (tanh), coarse-to-fine clamping, log-L1 loss
clamp_threshold: 0.99
loss_weight: 1.0
# beyond the paper (defaults = the paper): l1 | l2 on the log-transformed values, and the weight of the
# voxels inside the GT truncation band (|t| < 1) relative to the other valid voxels
norm: l1
band_weight: 1.0
# beyond the paper: add the accumulator's TSDF prior (accumulator=ray_cue) and its confidence to each scale's
# 1x1x1 conv, whose weights on them start at (prior_gain, 0) (atlas/heads/tsdf.py); auto: where the
# accumulator gives one (true: required, false: never)
use_prior: auto
prior_gain: 2.0
