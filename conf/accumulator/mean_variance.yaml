# the paper's running mean of back-projected features plus their per-voxel variance over the frames
name: mean
sampling: nearest   # nearest (as the release) or bilinear
with_variance: true    # the per-voxel variance over the frames next to the mean (beyond the paper; the CPU recipe)
supersample: 1        # f > 1: accumulate on the f-times finer grid, sub-voxels stacked as channels (beyond the paper)
coverage: false       # true: append the fraction of frames that saw each voxel (beyond the paper)
view_rays: false      # true: also average the world direction of each pixel's ray (which side a voxel was seen from)
