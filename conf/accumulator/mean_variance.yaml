# the paper's running mean of back-projected features plus their per-voxel variance over the frames
# (the ray cue without its ray march: atlas/accumulators/ray_cue.py)
name: ray_cue
sampling: nearest   # nearest (as the release) or bilinear
mean: true
variance: true
ray: false
