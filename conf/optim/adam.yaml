name: adam
lr: 5.0e-4
weight_decay: 0.0
scheduler: null
fused: true  # one fused kernel per parameter (CPU and GPU), the same update up to float rounding (tests/training/test_optim.py)
