# AdamW (decoupled weight decay) over the model's parameters; the keys as in adam.yaml (optim=adamw)
_target_: torch.optim.AdamW
_partial_: true
lr: 5.0e-4
weight_decay: 0.0   # as optim.name=adamw used to take it; AdamW decays decoupled from the gradient
fused: true
scheduler: null
