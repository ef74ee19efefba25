# the paper's running mean of back-projected features plus their per-voxel variance over the frames
name: mean
sampling: nearest   # nearest (as the release) or bilinear
with_variance: true    # the per-voxel variance over the frames next to the mean (beyond the paper; the CPU recipe)
