name: adam
lr: 5.0e-4
weight_decay: 0.0
scheduler: null
fused: true  # the fused Adam kernel (CPU and GPU): the same update up to float rounding, 1.6x faster on the CPU recipe
