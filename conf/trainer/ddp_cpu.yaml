# two CPU processes with gloo: for tests and debugging DDP without GPUs (no synced batchnorm on CPU)
accelerator: cpu
devices: 2
strategy: ddp_spawn
sync_batchnorm: false
precision: 32-true
max_steps: 4
max_epochs: -1
log_every_n_steps: 1
num_sanity_val_steps: 0
enable_progress_bar: true
