name: adam
lr: 5.0e-4
weight_decay: 0.0
scheduler: null
