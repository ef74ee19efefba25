# @package logger.wandb
# offline unless WANDB_API_KEY is set or mode: online
project: atlas
mode: null
run_name: null
