# Adam over the model's parameters: Hydra instantiates _target_ with the other keys (_partial_: the model
# passes its parameters; atlas/model/optim.py). scheduler is no argument of the optimiser: a learning-rate
# schedule, instantiated with the optimiser and stepped after every optimiser step, e.g.
# {_target_: atlas.model.optim.cosine_decay, _partial_: true, total_steps: 3000, min_ratio: 0.05}
# (experiment/synthetic_long.yaml) or {_target_: torch.optim.lr_scheduler.StepLR, _partial_: true, step_size: 1000}
_target_: torch.optim.Adam
_partial_: true
lr: 5.0e-4
weight_decay: 0.0
fused: true  # one fused kernel per parameter (CPU and GPU), the same update up to float rounding (tests/training/test_optim.py)
scheduler: null
