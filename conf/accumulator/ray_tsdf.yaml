# mean + variance (accumulator=mean_variance) plus the TSDF fused from each ray's least-variance depth and its
# confidence (two channels; atlas/geometry/ray_cost.py). Beyond the paper; measured in docs/results.md.
name: mean
sampling: nearest     # nearest (as the release) or bilinear
with_variance: true   # the per-voxel variance over the frames next to the mean (the ray cue's cost)
ray_tsdf: true        # append the ray-argmin TSDF and its confidence
ray_width: 40         # rays per image row (at most the feature map's width): 40x30 for 4:3 images
ray_min_views: 3      # a ray sample is a candidate where at least this many frames saw it
ray_trunc_vox: 3.0    # truncation of the fused TSDF, voxels (the ground truth's)
ray_max_depth_m: 3.0  # ray depths beyond this are not fused (the ground truth's cut-off)
