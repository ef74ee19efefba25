# @package callbacks.nonfinite
# a NaN / inf loss skips the step (no weight, optimizer state or batchnorm statistic changes; under DDP on
# every process); max_nonfinite_steps in a row stop the run (atlas/training/nonfinite.py)
_target_: atlas.training.nonfinite.NonFiniteSteps
max_in_a_row: ${max_nonfinite_steps}
