# the paper's back-projection along whole rays and running average over frames
name: mean
sampling: nearest   # nearest (as the release) or bilinear
with_variance: false  # true: append the per-voxel variance over frames (beyond the paper)
