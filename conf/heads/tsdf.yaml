# @package heads.tsdf
# TSDF at every decoded scale (tanh), coarse-to-fine clamping, log-L1 loss
clamp_threshold: 0.99
loss_weight: 1.0
