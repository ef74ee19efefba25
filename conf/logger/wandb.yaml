# @package logger.wandb
# Weights & Biases (atlas/training/loggers.py): offline unless WANDB_API_KEY is set or mode: online
_target_: atlas.training.loggers.wandb_logger
save_dir: ${out_dir}
project: atlas
mode: null       # null: online with WANDB_API_KEY, else offline | online | offline
run_name: null   # the run's name on wandb (null: wandb picks one)
