# learned placement along the rays: a 2D head predicts per-pixel depth-bin probabilities,
# each voxel takes its pixel's feature weighted by the probability of its depth (weighted running mean),
# plus one channel with the accumulated placement weight for the decoder
name: ray_placement
num_bins: 64          # log-spaced bin centres over [min_depth_m, max_depth_m]
min_depth_m: 0.2
max_depth_m: 5.0
hidden_channels: 32   # width of the 2D depth head
eps: 0.01             # smallest weight sum divided by (one uniformly placed frame = 1)
depth_loss: false     # true: cross-entropy against GT depth (needs data.dataset.load_depth=true)
depth_loss_weight: 0.1
