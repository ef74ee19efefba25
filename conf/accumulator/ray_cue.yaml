# the photo-consistency cue (atlas/accumulators/ray_cue.py; beyond the paper, measured in docs/results.md):
# the paper's mean, the per-voxel variance over the frames, and the TSDF fused from each ray's
# least-variance depth with its confidence (atlas/geometry/ray_cost.py). The CPU recipe's accumulator.
name: ray_cue
sampling: nearest     # nearest (as the release) or bilinear
mean: true            # the mean feature (C channels)
variance: true        # the variance over the frames (C channels)
ray: true             # the ray-argmin TSDF and its confidence (2 channels: the TSDF prior)
normalise: none       # none | frame: each frame's channels standardised over its pixels first (gain, white balance)
ray_width: 40         # rays per image row (at most the feature map's width): 40x30 for 4:3 images
ray_min_views: 3      # a ray sample is a candidate where at least this many frames saw it
ray_trunc_vox: 3.0    # truncation of the fused TSDF, voxels (the ground truth's)
ray_max_depth_m: 3.0  # ray depths beyond this are not fused (the ground truth's cut-off)
