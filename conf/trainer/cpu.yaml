accelerator: cpu
devices: 1
precision: auto    # bf16-mixed where this CPU runs bf16 natively (AVX-512 BF16 / AMX), else 32-true (atlas.runtime.precision)
max_steps: 1200
max_epochs: -1
log_every_n_steps: 10
check_val_every_n_epoch: 1
num_sanity_val_steps: 0
enable_progress_bar: true
