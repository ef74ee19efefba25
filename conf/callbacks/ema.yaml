# @package callbacks.ema
# a moving average of the weights (decay d per optimizer step, warmed up as min(d, (1+n)/(10+n))): validation,
# checkpoints and so reconstruction use the average; the live weights ride along for resume=auto
# (atlas/training/ema.py). Opt-in: callbacks=[checkpoint,nonfinite,ema]
_target_: atlas.training.ema.WeightAverage
decay: 0.995
