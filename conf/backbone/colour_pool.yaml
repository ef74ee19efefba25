# no learned 2D weights: the normalised image pooled to the stride-4 grid (3 channels); an ablation of the 2D CNN
name: colour_pool
