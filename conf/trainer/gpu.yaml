accelerator: gpu
devices: 1
precision: 16-mixed
max_steps: 40000
max_epochs: -1
log_every_n_steps: 20
check_val_every_n_epoch: 1
enable_progress_bar: true
