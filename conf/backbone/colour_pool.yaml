# no learned 2D weights: the normalised image average-pooled by `stride` (3 channels; stride 1 = the image itself)
name: colour_pool
stride: 4
