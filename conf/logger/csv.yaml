# @package logger.csv
# metrics.csv and hparams.yaml under <out_dir>/csv/version_N (Hydra instantiates _target_ with the other keys)
_target_: pytorch_lightning.loggers.CSVLogger
save_dir: ${out_dir}
name: csv
