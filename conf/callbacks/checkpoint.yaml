# @package callbacks.checkpoint
# <out_dir>/checkpoints/last.ckpt every checkpoint_every_n_steps optimizer steps, overwritten in place (no
# last-v1.ckpt; resume=auto reads it). The training also writes it when it ends (atlas/training/run.py).
_target_: pytorch_lightning.callbacks.ModelCheckpoint
dirpath: ${out_dir}/checkpoints
save_last: true
save_top_k: 0
enable_version_counter: false
every_n_train_steps: ${checkpoint_every_n_steps}
