# the paper's back-projection along whole rays and running average over frames
name: mean
sampling: nearest   # nearest (as the release) or bilinear
with_variance: false  # true: append the per-voxel variance over frames (beyond the paper)
supersample: 1        # f > 1: accumulate on the f-times finer grid, sub-voxels stacked as channels (beyond the paper)
coverage: false       # true: append the fraction of frames that saw each voxel (beyond the paper)
view_rays: false      # true: also average the world direction of each pixel's ray (which side a voxel was seen from)
