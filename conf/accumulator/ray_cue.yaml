# the photo-consistency cue (atlas/accumulators/ray_cue.py; beyond the paper, measured in docs/results.md):
# the paper's mean, the per-voxel variance over the frames, and the TSDF fused from each ray's
# least-variance depth with its confidence (atlas/geometry/ray_cost.py). The CPU recipe's accumulator. With a
# fixed backbone (ncc, census, colour) the volume holds the ray TSDF and its confidence only (the 3D CNN then cleans
# up a geometric signal; with the mean and variance beside it, it leans on colours real rooms do not repeat:
# docs/results.md); a backbone with weights keeps its mean and variance too, so that they get a gradient.
name: ray_cue
sampling: nearest     # nearest (as the release) or bilinear
mean: auto            # the mean feature (C channels): auto = where the backbone has weights that train | true | false
variance: auto        # the variance over the frames (C channels): auto | true | false
ray: true             # the ray-argmin TSDF and its confidence (2 channels: the TSDF prior)
ray_width: 40         # rays per image row (at most the feature map's width): 40x30 for 4:3 images
ray_min_views: 3      # a ray sample is a candidate where at least this many frames saw it
ray_trunc_vox: 3.0    # truncation of the fused TSDF, voxels (the ground truth's)
ray_max_depth_m: 3.0  # ray depths beyond this are not fused (the ground truth's cut-off)
